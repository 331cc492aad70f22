"""Ray-cast a :class:`SensorSpec` against a :class:`Scene`: one scan with its ground truth.

Every shot of every laser is one ray from (0, 0, height[l]) (moved
horizontal_offset[l] to the left of the beam when set) in the direction
(cos i cos a, cos i sin a, sin i), i the laser's inclination and a the shot's
azimuth (see :mod:`rangekit.synth.spec`). The nearest of the ground plane and
the solids' faces (slab method in each box's own frame) is the return. Range
noise moves the point along its ray, so every point stays on its laser's
cone: z = height[l] + d tan(inclination[l]) up to ``angular_noise`` and the
storage ``quantum``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..boxes import Boxes
from .scene import Scene
from .spec import SensorSpec

SURFACE_GROUND, SURFACE_STRUCTURE, SURFACE_OBJECT = 0, 1, 2
SURFACE_NAMES: tuple[str, ...] = ("ground", "structure", "object")
"""What each point hit, indexed by ``SimScan.surface``."""

_MARKING_HALF_WIDTH = 0.075  # m


@dataclass
class SimScan:
    """A simulated scan in KITTI storage order (laser-major, shots in firing order).

    ``points`` (N, 4) float32 x, y, z (m, sensor frame) and reflectance in
    [0, 1]; ``laser`` (N,) int32 the true row (0 = highest beam); ``shot``
    (N,) int32 the shot index (azimuth = azimuth_offset[laser] + shot * 2 pi /
    azimuth_steps); ``surface`` (N,) uint8 index into ``SURFACE_NAMES``;
    ``box_index`` (N,) int32 the labelled object hit, -1 for none. ``boxes``
    are all of the scene's labelled objects (sensor frame) with attrs
    ``num_points`` (returns kept) and ``visible_fraction`` (share of the rays
    crossing the box within range that reach it first; NaN if none cross).
    """

    points: np.ndarray
    laser: np.ndarray
    shot: np.ndarray
    surface: np.ndarray
    box_index: np.ndarray
    boxes: Boxes
    spec: SensorSpec
    seed: int

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return f"SimScan({len(self)} points, {self.spec.num_lasers} lasers x {self.spec.azimuth_steps} shots, {self.boxes!r})"


def simulate(spec: SensorSpec, scene: Scene, seed: int = 0) -> SimScan:
    """Simulate one revolution of ``spec`` in ``scene``; same inputs, same bytes."""
    lasers, steps = spec.num_lasers, spec.azimuth_steps
    n_rays = lasers * steps
    rng = np.random.default_rng([11, seed])
    range_noise = rng.standard_normal(n_rays)
    angle_noise = rng.standard_normal((2, n_rays))
    drop = rng.random(n_rays) < spec.dropout
    reflectance_noise = rng.standard_normal(n_rays)

    azimuth = (spec.azimuth_offset[:, None] + np.arange(steps)[None, :] * spec.azimuth_step).reshape(-1)
    inclination = np.repeat(spec.inclination, steps)
    if spec.angular_noise > 0:
        azimuth = azimuth + spec.angular_noise * angle_noise[0]
        inclination = inclination + spec.angular_noise * angle_noise[1]
    if spec.azimuth_jitter > 0:  # its own stream, so scans without jitter keep their bytes
        azimuth = azimuth + spec.azimuth_jitter * np.random.default_rng([13, seed]).uniform(-1.0, 1.0, n_rays)
    cos_az, sin_az, cos_inc = np.cos(azimuth), np.sin(azimuth), np.cos(inclination)
    shift = np.repeat(spec.horizontal_offset, steps)
    origin = np.stack([-shift * sin_az, shift * cos_az, np.repeat(spec.height, steps)])
    direction = np.stack([cos_inc * cos_az, cos_inc * sin_az, np.sin(inclination)])
    reach = float(np.abs(spec.horizontal_offset).max())

    hit = _cast(origin, direction, azimuth, reach, scene, spec.max_range)
    albedo = _albedo(hit, origin, direction, scene)
    reflectance = np.clip(albedo * (0.4 + 0.6 * hit.cosine) + 0.02 * reflectance_noise, 0.0, 1.0)

    measured = hit.t + spec.range_noise * range_noise
    seen_to = spec.max_range * np.sqrt(np.minimum(reflectance / spec.bright_reflectance, 1.0))
    keep = np.isfinite(hit.t) & (measured >= spec.min_range) & (measured <= seen_to) & ~drop
    ray = np.flatnonzero(keep)
    xyz = direction[:, ray].T * measured[ray, None] + origin[:, ray].T
    if spec.quantum > 0:
        xyz = np.round(xyz / spec.quantum) * spec.quantum
    points = np.empty((len(ray), 4), dtype=np.float32)
    points[:, :3] = xyz
    points[:, 3] = np.round(reflectance[ray], 2)

    surface = hit.surface[ray].astype(np.uint8)
    box_index = np.where(surface == SURFACE_OBJECT, hit.index[ray], -1).astype(np.int32)
    num_objects = len(scene.objects)
    num_points = np.bincount(box_index[box_index >= 0], minlength=num_objects).astype(np.int32)
    first = np.bincount(hit.index[(hit.surface == SURFACE_OBJECT) & (hit.t <= spec.max_range)], minlength=num_objects)
    with np.errstate(invalid="ignore", divide="ignore"):
        visible = np.where(hit.crossing > 0, first / hit.crossing, np.nan)
    objects = scene.objects
    boxes = Boxes(
        objects.params.copy(),
        objects.class_names.copy(),
        objects.difficulty.copy(),
        {"num_points": num_points, "visible_fraction": visible},
    )
    return SimScan(
        points=points,
        laser=(ray // steps).astype(np.int32),
        shot=(ray % steps).astype(np.int32),
        surface=surface,
        box_index=box_index,
        boxes=boxes,
        spec=spec,
        seed=seed,
    )


@dataclass
class _Hits:
    """Nearest hit per ray: distance t (inf for none), surface kind, solid index, |cos incidence|."""

    t: np.ndarray
    surface: np.ndarray
    index: np.ndarray
    cosine: np.ndarray
    crossing: np.ndarray  # (M,) rays crossing each object within range


def _cast(
    origin: np.ndarray, direction: np.ndarray, azimuth: np.ndarray, reach: float, scene: Scene, max_range: float
) -> _Hits:
    """Nearest hit of each ray; ``reach`` (m) bounds how far any ray's origin is from the spin axis."""
    n = origin.shape[1]
    t = np.full(n, np.inf)
    surface = np.full(n, -1, dtype=np.int8)
    index = np.full(n, -1, dtype=np.int32)
    cosine = np.zeros(n)
    down = direction[2] < 0
    t_ground = (scene.ground_z - origin[2, down]) / direction[2, down]
    ahead = t_ground > 0
    rows = np.flatnonzero(down)[ahead]
    t[rows], surface[rows], cosine[rows] = t_ground[ahead], SURFACE_GROUND, -direction[2, rows]

    solids = np.vstack([scene.structures, scene.objects.params])
    kinds = np.r_[np.full(len(scene.structures), SURFACE_STRUCTURE), np.full(len(scene.objects), SURFACE_OBJECT)]
    indices = np.r_[np.arange(len(scene.structures)), np.arange(len(scene.objects))]
    crossing = np.zeros(len(scene.objects), dtype=np.int64)
    sweep = _AzimuthIndex(azimuth)
    for params, kind, solid in zip(solids, kinds, indices):
        rows = _rays_towards(params, sweep, reach)
        t_near, cos_near = _slab(params, origin[:, rows], direction[:, rows])
        if kind == SURFACE_OBJECT:
            crossing[solid] = int(np.count_nonzero(t_near <= max_range))
        closer = t_near < t[rows]
        rows = rows[closer]
        t[rows], surface[rows], index[rows], cosine[rows] = t_near[closer], kind, solid, cos_near[closer]
    return _Hits(t, surface, index, cosine, crossing)


def _wrap(angle: np.ndarray | float) -> np.ndarray:
    return np.mod(np.asarray(angle) + math.pi, 2.0 * math.pi) - math.pi


class _AzimuthIndex:
    """Rays sorted by azimuth, so the rays within an azimuth interval are two slices away."""

    def __init__(self, azimuth: np.ndarray):
        wrapped = _wrap(azimuth)
        self.order = np.argsort(wrapped, kind="stable")
        self.sorted = wrapped[self.order]

    def within(self, low: float, high: float) -> np.ndarray:
        """Rays with azimuth in [low, high] (radians, high - low < 2 pi), in increasing ray order."""
        start = float(_wrap(low))
        end = start + (high - low)
        pieces = [(start, min(end, math.pi))]
        if end > math.pi:  # the interval runs past +pi and continues from -pi
            pieces.append((-math.pi, end - 2.0 * math.pi))
        rows = [
            self.order[np.searchsorted(self.sorted, lo, "left") : np.searchsorted(self.sorted, hi, "right")]
            for lo, hi in pieces
        ]
        return np.sort(np.concatenate(rows))

    def __len__(self) -> int:
        return len(self.order)


def _rays_towards(params: np.ndarray, sweep: _AzimuthIndex, reach: float) -> np.ndarray:
    """Indices of the rays that may hit the box: their azimuth falls within its footprint seen
    from the spin axis, widened for ray origins up to ``reach`` metres off the axis."""
    cx, cy, _, length, width, _, heading = params
    c, s = math.cos(heading), math.sin(heading)
    nearest = math.hypot(cx, cy) - math.hypot(length, width) / 2
    if nearest <= reach:
        return np.arange(len(sweep))  # the footprint (nearly) surrounds the spin axis
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * [length / 2, width / 2]
    corners = local @ np.array([[c, s], [-s, c]]) + [cx, cy]
    centre = math.atan2(cy, cx)
    rel = _wrap(np.arctan2(corners[:, 1], corners[:, 0]) - centre)
    widen = math.asin(reach / nearest) + 1e-9
    mid, half = centre + (rel.max() + rel.min()) / 2, (rel.max() - rel.min()) / 2 + widen
    return sweep.within(mid - half, mid + half)


def _slab(params: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance into an oriented box (inf when missed or starting inside) and |cos| at the entry face."""
    cx, cy, cz, length, width, height, heading = params
    c, s = math.cos(heading), math.sin(heading)
    dx, dy = origin[0] - cx, origin[1] - cy
    start = [c * dx + s * dy, -s * dx + c * dy, origin[2] - cz]
    local = [c * direction[0] + s * direction[1], -s * direction[0] + c * direction[1], direction[2]]
    t_low, t_high = [], []
    for o, d, half in zip(start, local, (length / 2, width / 2, height / 2)):
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1, t2 = (-half - o) / d, (half - o) / d
        t_low.append(np.minimum(t1, t2))
        t_high.append(np.maximum(t1, t2))
    t_low, t_high = np.stack(t_low), np.stack(t_high)
    face = np.argmax(t_low, axis=0)
    t_near, t_far = t_low.max(axis=0), t_high.min(axis=0)
    cosine = np.abs(np.stack(local)[face, np.arange(len(face))])
    return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf), cosine


def _albedo(hit: _Hits, origin: np.ndarray, direction: np.ndarray, scene: Scene) -> np.ndarray:
    """Albedo of the surface each ray hits (0 where none); lane markings brighten the road."""
    albedo = np.zeros(len(hit.t))
    on = hit.surface == SURFACE_STRUCTURE
    albedo[on] = scene.structure_albedo[hit.index[on]]
    on = hit.surface == SURFACE_OBJECT
    albedo[on] = scene.object_albedo[hit.index[on]]
    on = np.flatnonzero(hit.surface == SURFACE_GROUND)
    albedo[on] = scene.ground_albedo
    if len(scene.marking_y):
        y = origin[1, on] + direction[1, on] * hit.t[on]
        marked = np.min(np.abs(y[:, None] - scene.marking_y[None, :]), axis=1) <= _MARKING_HALF_WIDTH
        albedo[on[marked]] = scene.marking_albedo
    return albedo
