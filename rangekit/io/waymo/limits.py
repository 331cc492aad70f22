"""Physical bounds on the numbers of a WOD record, and the cheap checks that apply them.

A record's CRC only proves that its bytes are the ones written; a flipped
bit before the CRC was computed, or a hostile file, still carries absurd
numbers. Every number the reader uses is checked where it enters against
the bounds below: generous (valid WOD data sits far inside them), so that
they reject only values no sensor or vehicle can produce. Each check
returns a description of the first problem (naming the field) or None; the
callers raise it as a ``FrameDecodeError`` (an ``InputError`` naming the
file and record).
"""
from __future__ import annotations

import math

import numpy as np

MAX_INCLINATION_RAD = math.pi / 2
"""Largest |beam inclination| (radians): a beam cannot point beyond straight up or down.
WOD's short-range lidars store exactly -pi/2 as their lower bound."""

ROTATION_TOLERANCE = 1e-3
"""Largest |R R^T - I| entry of an extrinsic's or pose's rotation, and largest deviation of a
4x4 transform's last row from (0, 0, 0, 1). WOD's are orthonormal to ~1e-15."""

MAX_EXTRINSIC_TRANSLATION_M = 10.0
"""Largest |translation| component (metres) of a laser extrinsic: every lidar sits on the vehicle
(WOD's are within 4.1 m of the vehicle origin)."""

MAX_POSE_TRANSLATION_M = 1e7
"""Largest |translation| component (metres) of a vehicle pose (frame pose or TOP pixel pose): beyond
the Earth's radius. WOD's global frames put poses within tens of kilometres."""

MAX_SWEEP_MOTION_M = 100.0
"""Largest |difference| (metres, per axis) between a TOP pixel pose's position and the frame pose's:
the vehicle moves less during one 0.1 s sweep (100 m is 3600 km/h)."""

MAX_POSE_ANGLE_RAD = 2 * math.pi
"""Largest |roll|, |pitch|, |yaw| (radians) of a TOP pixel pose (WOD's lie in [-pi, pi])."""

MAX_RANGE_M = 1000.0
"""Largest range (metres) in a range image; WOD's TOP lidar reaches ~80 m, the others ~26 m.
Ranges <= 0 mark pixels without a return (WOD writes 0 or -1) and are accepted."""

MAX_BOX_CENTRE_M = 1000.0
"""Largest |x|, |y|, |z| (metres, vehicle frame) of a label box centre (WOD labels reach ~80 m)."""

MAX_BOX_SIZE_M = 100.0
"""Largest box length, width or height (metres); sizes must also be > 0."""

MAX_HEADING_RAD = 2 * math.pi
"""Largest |heading| (radians) of a label box (WOD's lie in [-pi, pi])."""

MAX_SPEED_M_S = 200.0
"""Largest |speed| component (m/s) of a label (720 km/h)."""

DIFFICULTY_LEVELS = (0, 1, 2)
"""Label.DifficultyLevel values: UNKNOWN, LEVEL_1, LEVEL_2."""

MAX_MATRIX_BYTES = 64 << 20
"""Largest serialized ``MatrixFloat`` (bytes, inflated) a compressed range image or pose may
declare: 16x WOD's largest (the TOP pixel pose, 4.1 MB). Inflating stops at the declared size."""

RANGE_IMAGE_CHANNELS = ("range", "intensity", "elongation", "no_label_zone")
"""Channels of a WOD range image (``MatrixFloat`` [H, W, 4])."""


def _first_bad(values: np.ndarray, bad: np.ndarray, name: str) -> str:
    """'name[i] is v' for the first True of ``bad`` (flat index into ``values``)."""
    index = int(np.flatnonzero(bad.reshape(-1))[0])
    position = np.unravel_index(index, values.shape)
    where = "".join(f"[{int(i)}]" for i in position) if values.ndim else ""
    return f"{name}{where} is {float(values.reshape(-1)[index])!r}"


def rigid_transform_problem(matrix: np.ndarray, max_translation_m: float) -> str | None:
    """Problem of a (4, 4) transform that should be rigid: non-finite, not a rotation, bad last row, far away."""
    if not np.isfinite(matrix).all():
        return f"holds non-finite values ({_first_bad(matrix, ~np.isfinite(matrix), 'transform')})"
    rotation = matrix[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf, which fails the test below
        error = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
        determinant = float(np.linalg.det(rotation))
    if not error <= ROTATION_TOLERANCE or not determinant > 0:
        return f"rotation is not a rotation (|R R^T - I| = {error:.3g}, det {determinant:.3g})"
    if not np.abs(matrix[3] - (0.0, 0.0, 0.0, 1.0)).max() <= ROTATION_TOLERANCE:
        return f"last row is {matrix[3].tolist()}, expected [0, 0, 0, 1]"
    translation = matrix[:3, 3]
    if not np.abs(translation).max() <= max_translation_m:
        return f"translation {translation.tolist()} m is beyond {max_translation_m:g} m"
    return None


def inclinations_problem(values: np.ndarray, name: str) -> str | None:
    """Problem of beam inclinations (radians): non-finite or beyond +-pi/2."""
    bad = ~(np.abs(values) <= MAX_INCLINATION_RAD)  # NaN compares False: bad
    if bad.any():
        return f"{_first_bad(values, bad, name)} rad, outside [-pi/2, pi/2]"
    return None


def range_image_problem(image: np.ndarray) -> str | None:
    """Problem of an inflated [H, W, 4] range image: a non-finite value, or a range beyond ``MAX_RANGE_M``.

    Two passes over the image (finiteness of all channels, the largest range).
    """
    if not np.isfinite(image).all():
        bad = ~np.isfinite(image)
        row, column, channel = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), image.shape)
        return (f"holds {int(np.count_nonzero(bad))} non-finite values (first: "
                f"{RANGE_IMAGE_CHANNELS[channel]} {float(image[row, column, channel])!r} at row {row}, column {column})")
    farthest = float(image[..., 0].max(initial=0.0))
    if farthest > MAX_RANGE_M:
        row, column = np.unravel_index(int(np.argmax(image[..., 0])), image.shape[:2])
        return f"range {farthest!r} m at row {row}, column {column} is beyond {MAX_RANGE_M:g} m"
    return None


def pixel_pose_problem(table: np.ndarray) -> str | None:
    """Problem of TOP pixel poses [..., 6] (roll, pitch, yaw radians; x, y, z metres, global frame): non-finite or absurd."""
    angles, positions = table[..., :3], table[..., 3:]
    bad = ~(np.abs(angles) <= MAX_POSE_ANGLE_RAD)
    if bad.any():
        return f"holds a non-finite or absurd angle ({_first_bad(angles, bad, 'angle')} rad, limit {MAX_POSE_ANGLE_RAD:.4g})"
    bad = ~(np.abs(positions) <= MAX_POSE_TRANSLATION_M)
    if bad.any():
        return f"holds a non-finite or absurd position ({_first_bad(positions, bad, 'position')} m, limit {MAX_POSE_TRANSLATION_M:g})"
    return None


def sweep_motion_problem(table: np.ndarray, frame_position: np.ndarray) -> str | None:
    """Problem of TOP pixel poses [..., 6] whose positions lie farther than ``MAX_SWEEP_MOTION_M`` from
    ``frame_position`` (the frame pose's translation, metres)."""
    positions = table[..., 3:]
    bad = ~(np.abs(positions - frame_position) <= MAX_SWEEP_MOTION_M)
    if bad.any():
        return (f"holds a position far from the frame pose's ({_first_bad(positions, bad, 'position')} m, "
                f"frame pose at {np.asarray(frame_position).tolist()} m, limit {MAX_SWEEP_MOTION_M:g} m)")
    return None


def labels_problem(labels: dict[str, np.ndarray]) -> str | None:
    """Problem of decoded laser labels (``frame.decode_labels`` columns), naming the label and field."""
    box = labels["box"]
    for columns, limit, low, field, unit in (
        (slice(0, 3), MAX_BOX_CENTRE_M, -MAX_BOX_CENTRE_M, ("center_x", "center_y", "center_z"), "m"),
        (slice(3, 6), MAX_BOX_SIZE_M, 0.0, ("length", "width", "height"), "m"),
        (slice(6, 7), MAX_HEADING_RAD, -MAX_HEADING_RAD, ("heading",), "rad"),
    ):
        values = box[:, columns]
        # sizes must be > 0, the others >= -limit; NaN fails both comparisons
        ok = (values > low if low == 0.0 else values >= low) & (values <= limit)
        if not ok.all():
            label, column = np.unravel_index(int(np.flatnonzero(~ok.reshape(-1))[0]), values.shape)
            bound = f"in (0, {limit:g}]" if low == 0.0 else f"within +-{limit:g}"
            return f"laser_labels[{label}].box.{field[column]} is {float(values[label, column])!r} {unit}, expected {bound}"
    speed = labels["speed"]
    bad = ~(np.abs(speed) <= MAX_SPEED_M_S)
    if bad.any():
        label, column = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), speed.shape)
        return (f"laser_labels[{label}].metadata.speed_{'xy'[column]} is {float(speed[label, column])!r} m/s, "
                f"beyond {MAX_SPEED_M_S:g}")
    for name in ("num_lidar_points_in_box", "num_top_lidar_points_in_box"):
        bad = labels[name] < 0
        if bad.any():
            label = int(np.flatnonzero(bad)[0])
            return f"laser_labels[{label}].{name} is {int(labels[name][label])}, expected >= 0"
    for name in ("detection_difficulty_level", "tracking_difficulty_level"):
        bad = ~np.isin(labels[name], DIFFICULTY_LEVELS)
        if bad.any():
            label = int(np.flatnonzero(bad)[0])
            return f"laser_labels[{label}].{name} is {int(labels[name][label])}, expected one of {DIFFICULTY_LEVELS}"
    return None
