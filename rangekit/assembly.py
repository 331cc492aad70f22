"""Assembly: a point cloud -> an L x A :class:`~rangekit.range_image.RangeImage`.

Each point goes to the pixel (laser row, azimuth column) that the sensor model
(:meth:`LaserIntrinsics.assign`) gives it. Where several points share a pixel
the closest one (smallest range; ties: lowest input index) is kept in the main
image and the others go to extra layers in order of range, so every input
point stays recoverable. ``layers=n`` caps the number of layers; points beyond
the cap are dropped and counted.

Nothing is lost silently. Every input point ends up with a status
(``RangeImage.point_status``, codes in :data:`POINT_STATUS`) and ``stats``
counts each: ``input`` = ``layer0`` + ``extra_layers`` + ``dropped`` +
``nonfinite`` + ``zero_range`` + ``outside_vertical_fov`` + ``outside_crop``.
With ``invalid="raise"`` non-finite, zero-range and out-of-view points raise
an :class:`~rangekit.errors.InputError` instead of being counted.
"""
from __future__ import annotations

import math
import re

import numpy as np

from .conventions import CHANNEL_INDEX, CHANNELS, TWO_PI, azimuth_to_column
from .errors import ConfigError, InputError
from .frame import Frame
from .range_image import RangeImage
from .sensor import LaserIntrinsics

POINT_KEPT = 0
POINT_NONFINITE = 1
POINT_ZERO_RANGE = 2
POINT_OUTSIDE_VERTICAL_FOV = 3
POINT_OUTSIDE_CROP = 4
POINT_LAYER_CAP = 5
POINT_STATUS: dict[int, str] = {
    POINT_KEPT: "kept",
    POINT_NONFINITE: "nonfinite",
    POINT_ZERO_RANGE: "zero_range",
    POINT_OUTSIDE_VERTICAL_FOV: "outside_vertical_fov",
    POINT_OUTSIDE_CROP: "outside_crop",
    POINT_LAYER_CAP: "dropped",
}
"""``RangeImage.point_status`` codes and the ``stats`` key counting each (kept: layer0 + extra_layers)."""

FOV_PRESETS: dict[str, tuple[float, float]] = {"front90": (math.pi / 4, -math.pi / 4)}
"""Named crops as (left, right) edge azimuths, radians. ``"frontNN"`` works for any NN degrees."""

DEFAULT_POINT_FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity")


def fov_columns(fov, full_width: int) -> tuple[int, int]:
    """(column_offset, width) of a horizontal crop of a ``full_width`` sweep.

    ``fov`` is None / ``"full"`` (the whole sweep), a preset name
    (``"front90"``; ``"frontNN"`` for NN degrees centred straight ahead), or
    ``(left, right)``: the azimuths (radians, sensor frame) of the crop's left
    and right edges; the crop runs clockwise from left to right, so
    ``(pi/4, -pi/4)`` is the 90 degrees in front and may wrap past +-pi.
    Edges snap to the nearest column boundary.
    """
    if fov is None or (isinstance(fov, str) and fov in ("full", "360")):
        return 0, full_width
    if isinstance(fov, str):
        if fov in FOV_PRESETS:
            left, right = FOV_PRESETS[fov]
        else:
            match = re.fullmatch(r"front(\d+(?:\.\d+)?)", fov)
            if not match or not 0 < float(match.group(1)) <= 360:
                raise ConfigError(f"unknown fov {fov!r}: use None, 'full', 'front90', 'frontNN' or (left, right) azimuths")
            half = math.radians(float(match.group(1))) / 2
            left, right = half, -half
    else:
        try:
            left, right = (float(v) for v in fov)
        except (TypeError, ValueError):
            raise ConfigError(f"fov must be a name or (left, right) azimuths in radians, got {fov!r}") from None
        if not (math.isfinite(left) and math.isfinite(right)):
            raise ConfigError(f"fov azimuths must be finite, got {fov!r}")
    span = (left - right) % TWO_PI or TWO_PI
    width = int(round(span * full_width / TWO_PI))
    if width < 1:
        raise ConfigError(f"fov {fov!r} is narrower than one of {full_width} columns")
    if width >= full_width:
        return 0, full_width
    offset = int(round(float(azimuth_to_column(left, full_width)))) % full_width
    return offset, width


def _point_columns(points, point_fields):
    if isinstance(points, Frame):
        points, point_fields = points.points, points.point_fields
    points = np.asarray(points)
    fields = tuple(point_fields or DEFAULT_POINT_FIELDS[: points.shape[-1] if points.ndim == 2 else 4])
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"points must be an (N, >=3) array, got shape {points.shape}")
    if len(fields) != points.shape[1]:
        raise InputError(f"point_fields {fields} name {len(fields)} columns, the points have {points.shape[1]}")
    for name in ("x", "y", "z"):
        if name not in fields:
            raise InputError(f"point_fields {fields} lack {name!r}")
    return points, fields


def _raise_invalid(status: np.ndarray, code: int, what: str) -> None:
    bad = np.flatnonzero(status == code)
    if bad.size:
        raise InputError(f"{bad.size} of {len(status)} points {what} (first: point {int(bad[0])})", record=int(bad[0]))


def _outside_vertical_fov(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, row: np.ndarray, intrinsics: LaserIntrinsics, margin: float
) -> np.ndarray:
    """True where a point of an edge row lies beyond the edge beam by more than ``margin`` beam spacings."""
    outside = np.zeros(len(row), dtype=bool)
    inc, height = intrinsics.inclination, intrinsics.height
    if len(inc) < 2:
        return outside
    for edge, neighbour, sign in ((0, 1, 1.0), (len(inc) - 1, len(inc) - 2, -1.0)):
        sel = np.flatnonzero(row == edge)
        if sel.size == 0:
            continue
        d = np.hypot(x[sel].astype(np.float64), y[sel].astype(np.float64))
        seen = np.arctan2(z[sel].astype(np.float64) - height[edge], d)
        spacing = abs(inc[edge] - inc[neighbour])
        outside[sel] = sign * (seen - inc[edge]) > margin * spacing
    return outside


def _layer_ranks(pix: np.ndarray, rng: np.ndarray, num_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """Rank of each point among the points of its pixel by (range, input order); 0 = closest.

    Returns ``(shared, rank)``: the indices of the points whose pixel holds
    more than one point, and their ranks (every other point has rank 0).
    """
    shared = np.flatnonzero(np.bincount(pix, minlength=num_pixels)[pix] > 1)
    if shared.size == 0:
        return shared, np.zeros(0, dtype=np.int64)
    # Positive float32 ranges order like their bit patterns: one int64 key (pixel, range).
    key = (pix[shared] << 32) | rng[shared].view(np.uint32).astype(np.int64)
    order = np.argsort(key, kind="stable")
    sorted_pix = pix[shared][order]
    pos = np.arange(shared.size)
    first = np.ones(shared.size, dtype=bool)
    first[1:] = sorted_pix[1:] != sorted_pix[:-1]
    rank = np.empty(shared.size, dtype=np.int64)
    rank[order] = pos - np.maximum.accumulate(np.where(first, pos, 0))
    return shared, rank


def assemble(
    points,
    intrinsics: LaserIntrinsics,
    width: int | str = 2048,
    fov: str | tuple[float, float] | None = None,
    layers: int | None = None,
    point_fields: tuple[str, ...] | None = None,
    invalid: str = "drop",
    vertical_margin: float = 0.5,
    rows: np.ndarray | None = None,
) -> RangeImage:
    """Project a point cloud into an L x A range image with collision layers.

    ``points`` (N, C) in the sensor frame (metres), columns named by
    ``point_fields`` (default x, y, z, intensity; an ``elongation`` column is
    used when present, else that channel is 0), or a :class:`Frame`.
    ``width`` is the number of columns of the full 360 degree sweep, or
    ``"native"`` for ``intrinsics.azimuth_steps``. ``fov`` crops columns (see
    :func:`fov_columns`; ``"front90"`` for KITTI's labelled field of view).
    ``layers`` caps the number of layers (None: as many as needed).
    ``invalid``: ``"drop"`` counts non-finite, zero-range and out-of-view
    points in ``stats``; ``"raise"`` raises an ``InputError``. A point of the
    top (bottom) row more than ``vertical_margin`` beam spacings above (below)
    its beam is outside the vertical field of view. ``rows`` (N,) gives each
    point's laser row when the input says it (a ring column mapped to
    rangekit's row order); None: the sensor model assigns them. An empty
    cloud gives an empty image.
    """
    points, fields = _point_columns(points, point_fields)
    full_width = _check_options(intrinsics, width, layers, invalid, vertical_margin)
    offset, crop_width = fov_columns(fov, full_width)
    height, n = intrinsics.num_lasers, len(points)

    status, ids, xyzr = _valid_points(points, fields, invalid)
    if rows is None:
        row, col = intrinsics.assign(_assign_input(points, fields, ids, xyzr), full_width)
    else:
        row = _given_rows(rows, n, intrinsics.num_lasers)[ids]
        col = intrinsics.columns(_assign_input(points, fields, ids, xyzr), row, full_width)
    row, j = row.astype(np.int64), col.astype(np.int64)
    if offset:
        j = (j - offset) % full_width
    vertical_out = _outside_vertical_fov(*xyzr[:3], row, intrinsics, vertical_margin)
    status[ids[vertical_out]] = POINT_OUTSIDE_VERTICAL_FOV
    if invalid == "raise":
        _raise_invalid(status, POINT_OUTSIDE_VERTICAL_FOV, "lie outside the lasers' vertical field of view")
    in_crop = j < crop_width
    status[ids[~vertical_out & ~in_crop]] = POINT_OUTSIDE_CROP
    inside = in_crop & ~vertical_out
    if not inside.all():
        sel = np.flatnonzero(inside)
        ids, row, j, xyzr = ids[sel], row[sel], j[sel], tuple(a[sel] for a in xyzr)

    pix = row * crop_width + j
    shared, shared_rank = _layer_ranks(pix, xyzr[3], height * crop_width)
    num_layers = int(shared_rank.max()) + 1 if shared.size else 1
    if layers is not None and num_layers > layers:
        status[ids[shared[shared_rank >= layers]]] = POINT_LAYER_CAP
        num_layers = layers
    point_row, point_col, point_layer = (_per_point(values, ids, n) for values in (row, j, 0))
    point_layer[ids[shared]] = np.where(shared_rank < num_layers, shared_rank, -1)

    channels = _channels(points, fields, ids, xyzr)
    geometry = (height, crop_width, offset, full_width)
    # Layer 0: write every point, then rewrite the shared pixels with their closest point.
    main = _layer_images(1, *geometry)[0]
    _scatter(main, channels, pix, ids, None)
    _scatter(main, channels, pix, ids, shared[shared_rank == 0])
    # The extra layers are views of one (L, ...) block, so a Sample stacks them without a copy.
    extra = _layer_images(num_layers - 1, *geometry)
    for k, layer in enumerate(extra, start=1):
        _scatter(layer, channels, pix, ids, shared[shared_rank == k])
    stats = {name: int(np.count_nonzero(status == code)) for code, name in POINT_STATUS.items() if code != POINT_KEPT}
    stats.update(
        input=n,
        layer0=len(ids) - int(np.count_nonzero(shared_rank > 0)),
        extra_layers=int(np.count_nonzero((shared_rank > 0) & (shared_rank < num_layers))),
        layers=num_layers,
    )
    return RangeImage(
        tensor=main.tensor,
        mask=main.mask,
        point_index=main.point_index,
        column_offset=offset,
        full_width=full_width,
        layers=extra,
        stats=stats,
        point_row=point_row,
        point_col=point_col,
        point_layer=point_layer,
        point_status=status,
    )


def _given_rows(rows, n: int, num_lasers: int) -> np.ndarray:
    """``rows`` as (n,) int64 laser rows, each in 0 .. num_lasers - 1; an ``InputError`` naming the first bad one."""
    rows = np.asarray(rows)
    if rows.shape != (n,) or not np.issubdtype(rows.dtype, np.integer):
        raise InputError(f"rows must be ({n},) whole laser rows, one per point; got {rows.dtype} of shape {rows.shape}")
    outside = (rows < 0) | (rows >= num_lasers)
    if outside.any():
        first = int(np.argmax(outside))
        raise InputError(f"{int(outside.sum())} of {n} points have a row outside 0..{num_lasers - 1} (first: point "
                         f"{first}, row {int(rows[first])})", record=first)
    return rows.astype(np.int64)


def _check_options(intrinsics, width, layers, invalid: str, vertical_margin: float) -> int:
    """The full sweep's width in columns, after checking every option."""
    if not isinstance(intrinsics, LaserIntrinsics):
        raise ConfigError(f"intrinsics must be a LaserIntrinsics, got {type(intrinsics).__name__}")
    if width == "native":
        width = int(intrinsics.azimuth_steps)
    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 1:
        raise ConfigError(f"width must be a positive number of columns or 'native', got {width!r}")
    if layers is not None and (isinstance(layers, bool) or not isinstance(layers, (int, np.integer)) or layers < 1):
        raise ConfigError(f"layers must be a positive layer count or None, got {layers!r}")
    if invalid not in ("drop", "raise"):
        raise ConfigError(f"invalid must be 'drop' or 'raise', got {invalid!r}")
    if not vertical_margin >= 0:
        raise ConfigError(f"vertical_margin is a non-negative number of beam spacings, got {vertical_margin!r}")
    return int(width)


def _valid_points(points: np.ndarray, fields: tuple[str, ...], invalid: str):
    """Status of every point (non-finite, zero range) and the x, y, z, range (float32) of the valid ones.

    Returns ``(status, ids, (x, y, z, range))`` with ``ids`` the valid points' indices.
    """
    n = len(points)
    x, y, z = (np.ascontiguousarray(points[:, fields.index(k)], dtype=np.float32) for k in ("x", "y", "z"))
    finite = np.ones(n, dtype=bool)
    for k in range(points.shape[1]):
        finite &= np.isfinite(points[:, k])
    with np.errstate(invalid="ignore", over="ignore"):  # float64 maths: the range rounded once, to float32
        rng = np.sqrt(np.square(x, dtype=np.float64) + np.square(y, dtype=np.float64) + np.square(z, dtype=np.float64))
    rng = rng.astype(np.float32)
    status = np.zeros(n, dtype=np.int8)
    status[~finite] = POINT_NONFINITE
    status[finite & ~(rng > 0)] = POINT_ZERO_RANGE
    if invalid == "raise":
        _raise_invalid(status, POINT_NONFINITE, "have non-finite values")
        _raise_invalid(status, POINT_ZERO_RANGE, "have zero range")
    ids = np.flatnonzero(status == POINT_KEPT)
    xyzr = (x, y, z, rng)
    if ids.size < n:
        xyzr = tuple(a[ids] for a in xyzr)
    return status, ids, xyzr


def _assign_input(points: np.ndarray, fields: tuple[str, ...], ids: np.ndarray, xyzr) -> np.ndarray:
    """(K, 3) points for ``LaserIntrinsics.assign``: the input itself when it already is that, no copy."""
    plain = ids.size == len(points) and points.dtype == np.float32 and fields[:3] == ("x", "y", "z")
    return points if plain else np.stack(xyzr[:3], axis=1)


def _channels(points: np.ndarray, fields: tuple[str, ...], ids: np.ndarray, xyzr) -> dict[str, np.ndarray]:
    """Per-point float32 channel values by ``CHANNELS`` name (absent ones stay 0 in the image)."""
    x, y, z, rng = xyzr
    with np.errstate(over="ignore"):  # |x| > 1e19 m squares to inf: atan2(z, inf) is still right
        inclination = np.arctan2(z, np.sqrt(x * x + y * y))
    channels = {"range": rng, "inclination": inclination, "azimuth": np.arctan2(y, x), "x": x, "y": y, "z": z}
    for name in ("intensity", "elongation"):
        if name in fields:
            column = points[:, fields.index(name)]
            channels[name] = np.ascontiguousarray(column if ids.size == len(points) else column[ids], dtype=np.float32)
    return channels


def _per_point(values, ids: np.ndarray, n: int) -> np.ndarray:
    """(n,) int32 holding ``values`` at ``ids`` and -1 elsewhere."""
    if ids.size == n:
        return np.broadcast_to(np.asarray(values, dtype=np.int32), (n,)).copy()
    out = np.full(n, -1, dtype=np.int32)
    out[ids] = values
    return out


def _layer_images(count: int, height: int, width: int, offset: int, full_width: int) -> list[RangeImage]:
    """``count`` empty images, views of one (count, ...) block of tensors, masks and point indices."""
    tensor = np.zeros((count, len(CHANNELS), height, width), dtype=np.float32)
    mask = np.zeros((count, height, width), dtype=bool)
    point_index = np.full((count, height, width), -1, dtype=np.int32)
    return [RangeImage(tensor[k], mask[k], point_index[k], column_offset=offset, full_width=full_width) for k in range(count)]


def _scatter(image: RangeImage, channels: dict[str, np.ndarray], pix: np.ndarray, ids: np.ndarray, sel: np.ndarray | None) -> None:
    """Write the points ``sel`` (all when None) into their pixels of ``image``; channels absent stay 0."""
    if sel is not None:
        pix, ids = pix[sel], ids[sel]
    tensor = image.tensor.reshape(len(CHANNELS), -1)
    for name, values in channels.items():
        tensor[CHANNEL_INDEX[name]][pix] = values if sel is None else values[sel]
    image.mask.reshape(-1)[pix] = True
    image.point_index.reshape(-1)[pix] = ids


def crop_columns(image: RangeImage, offset: int, width: int) -> RangeImage:
    """Columns ``offset .. offset + width - 1`` (wrapping) of a full-sweep image and its layers and fields."""
    cols = (offset + np.arange(width)) % image.width
    return RangeImage(
        tensor=np.ascontiguousarray(image.tensor[:, :, cols]),
        mask=np.ascontiguousarray(image.mask[:, cols]),
        point_index=np.ascontiguousarray(image.point_index[:, cols]),
        column_offset=offset,
        full_width=image.width,
        fields={k: np.ascontiguousarray(v[:, cols]) for k, v in image.fields.items()},
        layers=[crop_columns(layer, offset, width) for layer in image.layers],
    )
