"""Scene: what a simulated sensor sees — a ground plane, buildings and labelled objects.

Everything is in the sensor frame (x forward, y left, z up, metres). Solids
are oriented boxes (x, y, z centre, length, width, height, heading about +z),
as :mod:`rangekit.boxes` defines them. ``objects`` carry KITTI class names and
become labels; ``structures`` (buildings, walls, poles) are hit but unlabelled.
Albedos in [0, 1] set the reflectance of each surface.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..boxes import Boxes
from ..errors import ConfigError
from ..io.kitti import KITTI_CLASSES

LABEL_CLASSES: tuple[str, ...] = tuple(name for name in KITTI_CLASSES if name != "DontCare")
"""Classes a scene's labelled objects may have (KITTI's, without DontCare)."""

KITTI_SENSOR_HEIGHT = 1.73
"""Height of KITTI's velodyne above the road, metres."""

# Typical KITTI object sizes: (length, width, height) mean and 1-sigma, metres; albedo range.
_CLASS_SHAPES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float]]] = {
    "Car": ((3.9, 1.62, 1.53), (0.4, 0.1, 0.12), (0.15, 0.7)),
    "Van": ((5.1, 1.9, 2.2), (0.4, 0.1, 0.2), (0.2, 0.7)),
    "Truck": ((10.0, 2.6, 3.3), (2.0, 0.1, 0.3), (0.2, 0.6)),
    "Pedestrian": ((0.8, 0.62, 1.76), (0.15, 0.08, 0.12), (0.2, 0.45)),
    "Cyclist": ((1.76, 0.6, 1.74), (0.15, 0.08, 0.1), (0.25, 0.5)),
}

_EGO_CLEARANCE = (4.5, 2.0)
"""Half length and half width (m) of the ego vehicle's footprint, kept free of solids."""


@dataclass
class Scene:
    """Ground plane at ``ground_z`` plus unlabelled ``structures`` and labelled ``objects``.

    ``structures`` (K, 7) box params and ``structure_albedo`` (K,);
    ``objects`` velodyne-frame :class:`~rangekit.boxes.Boxes` with KITTI class
    names and ``object_albedo`` (M,). Lane markings are 0.15 m wide stripes
    on the ground along x at the lateral offsets ``marking_y`` (m).
    """

    structures: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    structure_albedo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    objects: Boxes = field(default_factory=Boxes.empty)
    object_albedo: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ground_z: float = -KITTI_SENSOR_HEIGHT
    ground_albedo: float = 0.45
    marking_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    marking_albedo: float = 0.85

    def __post_init__(self) -> None:
        self.structures = np.asarray(self.structures, dtype=np.float64).reshape(-1, 7)
        self.structure_albedo = np.asarray(self.structure_albedo, dtype=np.float64).reshape(-1)
        self.object_albedo = np.asarray(self.object_albedo, dtype=np.float64).reshape(-1)
        self.marking_y = np.asarray(self.marking_y, dtype=np.float64).reshape(-1)
        if len(self.structure_albedo) != len(self.structures):
            raise ConfigError("Scene: structure_albedo needs one value per structure")
        if len(self.object_albedo) != len(self.objects):
            raise ConfigError("Scene: object_albedo needs one value per object")
        unknown = sorted(set(self.objects.class_names) - set(LABEL_CLASSES))
        if unknown:
            raise ConfigError(f"Scene: object classes {unknown} are not KITTI label classes ({', '.join(LABEL_CLASSES)})")
        for name, sizes in (("structures", self.structures[:, 3:6]), ("objects", self.objects.sizes)):
            if np.any(sizes <= 0):
                raise ConfigError(f"Scene: {name} need positive length, width and height")

    @classmethod
    def random(cls, seed: int = 0, ground_z: float = -KITTI_SENSOR_HEIGHT) -> "Scene":
        """A plausible street, deterministic for ``seed``.

        A straight two-lane road along x, the sensor's car in the right-hand
        lane heading +x, with buildings (with gaps for side streets and
        driveways) on both sides, poles on the kerbs, cars, vans and the odd
        truck parked along the kerbs and driving in the lanes, pedestrians on
        the pavements and cyclists at the road edge. Nothing overlaps, and the
        ego vehicle's footprint around the sensor stays free.
        """
        return _StreetBuilder(np.random.default_rng([7, seed]), ground_z).build()


class _StreetBuilder:
    """Places solids without overlap, keeping a list of occupied footprints."""

    def __init__(self, rng: np.random.Generator, ground_z: float):
        self.rng = rng
        self.ground_z = ground_z
        self.footprints: list[np.ndarray] = []  # (4, 2) corners
        self.structures: list[list[float]] = []
        self.structure_albedo: list[float] = []
        self.objects: list[list[float]] = []
        self.names: list[str] = []
        self.object_albedo: list[float] = []

    def _free(self, params: list[float], clearance: float) -> bool:
        corners = _footprint(params)
        ex, ey = _EGO_CLEARANCE
        if _overlaps(corners, np.array([[ex, ey], [-ex, ey], [-ex, -ey], [ex, -ey]]), clearance):
            return False
        return not any(_overlaps(corners, other, clearance) for other in self.footprints)

    def _place_structure(self, params: list[float], albedo: float) -> None:
        if self._free(params, 0.1):
            self.footprints.append(_footprint(params))
            self.structures.append(params)
            self.structure_albedo.append(albedo)

    def _place_object(self, name: str, x: float, y: float, heading: float) -> None:
        mean, sigma, (lo, hi) = _CLASS_SHAPES[name]
        size = [round(max(m + s * self.rng.standard_normal(), 0.5 * m), 2) for m, s in zip(mean, sigma)]
        params = [x, y, self.ground_z + size[2] / 2.0, *size, heading]
        if self._free(params, 0.3):
            self.footprints.append(_footprint(params))
            self.objects.append(params)
            self.names.append(name)
            self.object_albedo.append(float(self.rng.uniform(lo, hi)))

    def build(self) -> Scene:
        rng = self.rng
        road_half = float(rng.uniform(4.0, 7.0))
        pavement = float(rng.uniform(2.0, 4.0))
        centre = road_half / 2.0  # the road's centre line, left of the ego car in the right-hand lane
        for side in (1.0, -1.0):
            front = centre + side * (road_half + pavement)
            x = -90.0
            while x < 90.0:
                if rng.random() < 0.25:
                    x += rng.uniform(4.0, 14.0)  # a side street or driveway
                length, depth = rng.uniform(8.0, 30.0), rng.uniform(8.0, 20.0)
                setback, height = rng.uniform(0.0, 2.0), rng.uniform(4.0, 25.0)
                cy = front + side * (setback + depth / 2.0)
                params = [x + length / 2.0, cy, self.ground_z + height / 2.0, length, depth, height, rng.normal(0.0, 0.02)]
                self._place_structure(params, float(rng.uniform(0.25, 0.6)))
                x += length
            back = front + side * rng.uniform(30.0, 45.0)  # the next block, seen through the gaps
            for bx in np.arange(-110.0, 110.0, 25.0):
                height = rng.uniform(6.0, 30.0)
                params = [bx + 12.5, back + side * 10.0, self.ground_z + height / 2.0, 22.0, 20.0, height, 0.0]
                self._place_structure(params, float(rng.uniform(0.25, 0.6)))
            kerb = centre + side * (road_half + 0.4)
            for px in np.arange(-80.0, 80.0, rng.uniform(12.0, 25.0)) + rng.uniform(0.0, 10.0):
                h = rng.uniform(3.0, 8.0)
                self._place_structure([px, kerb, self.ground_z + h / 2.0, 0.3, 0.3, h, 0.0], float(rng.uniform(0.3, 0.6)))
            # Parked vehicles along the kerb, then pedestrians on the pavement.
            for px in np.arange(-60.0, 60.0, 6.5):
                if rng.random() < 0.5:
                    name = "Van" if rng.random() < 0.15 else "Car"
                    heading = (0.0 if side < 0 else math.pi) + rng.normal(0.0, 0.05)
                    self._place_object(name, px + rng.uniform(-1.0, 1.0), centre + side * (road_half - 1.1), heading)
            for _ in range(int(rng.integers(2, 7))):
                px, py = rng.uniform(-40.0, 40.0), centre + side * (road_half + rng.uniform(0.8, pavement - 0.3))
                self._place_object("Pedestrian", px, py, rng.uniform(-math.pi, math.pi))
        # Traffic in the two lanes (driving on the right), and cyclists at the road edge.
        for _ in range(int(rng.integers(2, 6))):
            lane = 1.0 if rng.random() < 0.5 else -1.0
            name = "Truck" if rng.random() < 0.1 else ("Van" if rng.random() < 0.15 else "Car")
            heading = (math.pi if lane > 0 else 0.0) + rng.normal(0.0, 0.03)
            self._place_object(name, rng.uniform(-50.0, 50.0), centre + lane * road_half / 2.0, heading)
        for _ in range(int(rng.integers(1, 4))):
            lane = 1.0 if rng.random() < 0.5 else -1.0
            heading = (math.pi if lane > 0 else 0.0) + rng.normal(0.0, 0.1)
            self._place_object("Cyclist", rng.uniform(-30.0, 30.0), centre + lane * (road_half - 2.6), heading)
        objects = Boxes(
            np.array(self.objects, dtype=np.float64).reshape(-1, 7),
            np.array(self.names, dtype=str),
            np.full(len(self.names), -1, dtype=np.int8),
        )
        return Scene(
            structures=np.array(self.structures, dtype=np.float64).reshape(-1, 7),
            structure_albedo=np.array(self.structure_albedo),
            objects=objects,
            object_albedo=np.array(self.object_albedo),
            ground_z=self.ground_z,
            marking_y=centre + np.array([0.0, road_half - 0.2, -(road_half - 0.2)]),
        )


def _footprint(params: list[float]) -> np.ndarray:
    """(4, 2) corners of a box's footprint on the ground."""
    x, y, _, length, width, _, heading = params
    c, s = math.cos(heading), math.sin(heading)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * [length / 2.0, width / 2.0]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _overlaps(a: np.ndarray, b: np.ndarray, clearance: float) -> bool:
    """Whether two convex footprints come closer than ``clearance`` (separating-axis test)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for nx, ny in np.column_stack([-edges[:, 1], edges[:, 0]]):
            norm = math.hypot(nx, ny)
            pa, pb = a @ [nx / norm, ny / norm], b @ [nx / norm, ny / norm]
            if pa.max() + clearance <= pb.min() or pb.max() + clearance <= pa.min():
                return False
    return True
