"""Quality gates: measured checks that an estimate and every converted frame make sense.

A wrong laser model does not crash anything: it quietly puts points into the
wrong rows, into extra layers or outside the image. These gates turn such
results into errors before they reach a shard. Two kinds:

- **Estimate gates** (:func:`check_estimate`) on a ``LaserIntrinsics``
  estimated by the Hough estimator: the laser count (against the expected
  count when one is given), the share of points some laser explains, and
  per laser the residual RMS (mm) and the inclination's standard error
  relative to the gap to the neighbouring beam (rows swap when it nears 1/2).
- **Frame gates** (:func:`check_frame`) on one frame's point counts (the
  ``stats`` of its range image): of the points kept inside the ``--fov``
  crop, the fractions in layer 0 and in extra layers; of all the frame's
  points, the fractions invalid (non-finite or zero range) and outside the
  lasers' vertical field of view (counted over the whole sweep, as the
  assembly does); and the fullest row's points over the shots per
  revolution (a row cannot hold more single returns than its laser fires).

Thresholds are plain fields of :class:`QualityGates` (documented in
``docs/quality.md``); a failed gate is a :class:`GateFailure` saying what was
measured and what was expected, and :class:`QualityError` carries the list
and what to try.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from .errors import ConfigError, InputError

ADVICE = (
    "try --num-lasers N (or --sensor PRESET) for the lasers the sensor has, --intrinsics FILE with this "
    "sensor's calibration, or --accept-low-quality to write anyway (recorded in the manifest); "
    "thresholds: --gate NAME=VALUE (docs/quality.md)"
)
"""What a user can do when a gate fails (the CLI's options)."""

SENSOR_PRESETS: dict[str, int] = {
    "hdl-64e": 64,
    "hdl-32e": 32,
    "vlp-16": 16,
    "vlp-32c": 32,
    "vls-128": 128,
    "os-32": 32,
    "os-64": 64,
    "os-128": 128,
    "pandar64": 64,
    "pandar128": 128,
    "rs-32": 32,
}
"""Sensor names (``--sensor``) and the number of lasers each has, from the makers' datasheets."""


@dataclass
class QualityGates:
    """Thresholds of every gate (see :func:`frame_fractions` for what each fraction is of).

    Estimate: ``num_lasers`` the expected laser count (None: not checked),
    at least ``min_lasers``; at least ``min_inlier_fraction`` of the points
    within some laser's noise band; per laser a residual RMS of at most
    ``max_residual_rms_mm`` (height error along the beam, mm) and an
    inclination standard error of at most ``max_inclination_sigma_ratio``
    times the angle to its nearest neighbouring beam.
    Frame: at least ``min_layer0_fraction`` of the points in layer 0, at most
    ``max_extra_fraction`` in extra layers, ``max_invalid_fraction`` invalid
    (non-finite or zero range) and ``max_outside_vertical_fov_fraction``
    outside the lasers' vertical field of view; no row holding more than
    ``max_row_fill`` times the sensor's shots per revolution (checked only
    where the intrinsics carry a measured shot grid).
    """

    num_lasers: int | None = None
    min_lasers: int = 4
    min_inlier_fraction: float = 0.9
    max_residual_rms_mm: float = 50.0
    max_inclination_sigma_ratio: float = 0.25
    min_layer0_fraction: float = 0.2
    max_extra_fraction: float = 0.8
    max_invalid_fraction: float = 0.5
    max_outside_vertical_fov_fraction: float = 0.02
    max_row_fill: float = 1.5

    def __post_init__(self) -> None:
        if self.num_lasers is not None and (not isinstance(self.num_lasers, int) or self.num_lasers < 1):
            raise ConfigError(f"the expected number of lasers must be a positive whole number, got {self.num_lasers!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "num_lasers" and not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ConfigError(f"quality gate {f.name} must be a finite non-negative number, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "QualityGates":
        return cls(**data)

    def with_overrides(self, assignments: list[str]) -> "QualityGates":
        """A copy with ``NAME=VALUE`` assignments (the CLI's ``--gate``) applied."""
        names = {f.name: f for f in fields(self) if f.name != "num_lasers"}
        values = self.to_dict()
        for text in assignments:
            name, sep, raw = text.partition("=")
            name = name.strip()
            if not sep or name not in names:
                raise ConfigError(f"--gate takes NAME=VALUE with NAME one of {', '.join(sorted(names))}; got {text!r}")
            try:
                values[name] = int(raw) if name == "min_lasers" else float(raw)
            except ValueError:
                raise ConfigError(f"--gate {name}: {raw!r} is not a number") from None
        return QualityGates(**values)


@dataclass(frozen=True)
class GateFailure:
    """One failed gate: which (``gate``, a ``QualityGates`` field), the value measured and the limit."""

    gate: str
    measured: float
    limit: float
    what: str

    def describe(self) -> str:
        return f"{self.what}: measured {_number(self.measured)}, {_relation(self.gate)} {_number(self.limit)} ({self.gate})"

    def to_dict(self) -> dict[str, Any]:
        return {"gate": self.gate, "measured": float(self.measured), "limit": float(self.limit), "what": self.what}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "GateFailure":
        return cls(str(data["gate"]), float(data["measured"]), float(data["limit"]), str(data["what"]))


class QualityError(InputError):
    """Data that reads fine but fails a quality gate; ``failures`` lists the gates."""

    def __init__(self, subject: str, failures: list[GateFailure], path: str | None = None,
                 record: int | str | None = None, hint: str = ""):
        self.subject = subject
        self.failures = list(failures)
        listed = "; ".join(f.describe() for f in self.failures)
        super().__init__(f"{subject} fails the quality gates: {listed}. {ADVICE}{hint}", path, record)


def _relation(gate: str) -> str:
    if gate == "num_lasers":
        return "expected"
    return "expected at least" if gate.startswith("min_") else "expected at most"


def _number(value: float) -> str:
    return f"{int(value)}" if float(value).is_integer() else f"{value:.4g}"


def check_estimate(intrinsics, gates: QualityGates) -> list[GateFailure]:
    """The estimate gates a Hough-estimated ``LaserIntrinsics`` fails (empty when it passes).

    Intrinsics without the estimator's diagnostics (loaded from a calibration
    file) are checked for their laser count only.
    """
    failures = []
    count = intrinsics.num_lasers
    if gates.num_lasers is not None and count != gates.num_lasers:
        failures.append(GateFailure("num_lasers", count, gates.num_lasers, "lasers found"))
    if count < gates.min_lasers:
        failures.append(GateFailure("min_lasers", count, gates.min_lasers, "lasers found"))
    diagnostics = intrinsics.diagnostics or {}
    if not isinstance(diagnostics, dict):
        raise InputError(f"the intrinsics' diagnostics must be an object, got {type(diagnostics).__name__}")
    per = diagnostics.get("per_laser")
    if not per:
        return failures
    inliers = diagnostics.get("inlier_fraction")
    if inliers is not None and not isinstance(inliers, (int, float)):
        raise InputError(f"diagnostics.inlier_fraction must be a number, got {inliers!r}")
    if inliers is not None and inliers < gates.min_inlier_fraction:
        failures.append(GateFailure("min_inlier_fraction", inliers, gates.min_inlier_fraction,
                                    "share of the points within some laser's noise band"))
    rms = _per_laser(per, "residual_rms_mm", count)
    worst = int(np.argmax(rms))
    if rms[worst] > gates.max_residual_rms_mm:
        bad = int(np.count_nonzero(rms > gates.max_residual_rms_mm))
        failures.append(GateFailure("max_residual_rms_mm", rms[worst], gates.max_residual_rms_mm,
                                    f"residual RMS (mm) of row {worst} ({bad} of {count} rows over the limit)"))
    ratio = inclination_sigma_ratio(intrinsics)
    if ratio is not None and len(ratio):
        worst = int(np.argmax(ratio))
        if ratio[worst] > gates.max_inclination_sigma_ratio:
            bad = int(np.count_nonzero(ratio > gates.max_inclination_sigma_ratio))
            failures.append(GateFailure("max_inclination_sigma_ratio", ratio[worst], gates.max_inclination_sigma_ratio,
                                        f"inclination standard error of row {worst} over the gap to its neighbour "
                                        f"({bad} of {count} rows over the limit)"))
    return failures


def _per_laser(per: Any, key: str, count: int) -> np.ndarray:
    """``per_laser[key]`` of the estimator's diagnostics as (count,) floats; ``InputError`` when malformed."""
    values = per.get(key) if isinstance(per, dict) else None
    try:
        array = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is None or array.shape != (count,) or not np.isfinite(array).all():
        raise InputError(f"diagnostics.per_laser.{key} must list one finite number per laser ({count}), got "
                         f"{str(values)[:60]}")
    return array


def inclination_sigma_ratio(intrinsics) -> np.ndarray | None:
    """Per row, the inclination's standard error over the angle to the nearest other beam (None: unknown)."""
    per = (intrinsics.diagnostics or {}).get("per_laser", {})
    if "inclination_sigma_mrad" not in per:
        return None
    sigma = _per_laser(per, "inclination_sigma_mrad", intrinsics.num_lasers) / 1000.0
    if intrinsics.num_lasers < 2:
        return np.zeros(len(sigma))
    spacing = np.abs(np.diff(np.asarray(intrinsics.inclination, dtype=float)))
    gap = np.minimum(np.r_[spacing, np.inf], np.r_[np.inf, spacing])
    return sigma / np.maximum(gap, 1e-12)


def frame_fractions(stats: dict[str, int]) -> dict[str, float]:
    """Where a frame's points went, as fractions.

    ``layer0`` and ``extra`` (extra layers and over the ``--layers`` cap) are
    of the points kept inside the ``--fov`` crop; ``invalid`` (non-finite or
    zero range) and ``outside_vertical_fov`` of all the frame's points: the
    assembly counts those over the whole sweep, before cropping. ``stats``
    are a range image's counts (``rangekit.assembly``'s keys; a Waymo frame
    has no invalid or out-of-view points); no points give zeros.
    """
    total = stats.get("input", 0)
    kept = stats.get("layer0", 0) + stats.get("extra_layers", 0) + stats.get("dropped", 0)
    return {
        "layer0": stats.get("layer0", 0) / kept if kept else 0.0,
        "extra": (stats.get("extra_layers", 0) + stats.get("dropped", 0)) / kept if kept else 0.0,
        "invalid": (stats.get("nonfinite", 0) + stats.get("zero_range", 0)) / total if total else 0.0,
        "outside_vertical_fov": stats.get("outside_vertical_fov", 0) / total if total else 0.0,
    }


def check_frame(stats: dict[str, int], gates: QualityGates, shots_per_revolution: int | None = None) -> list[GateFailure]:
    """The frame gates one frame's ``stats`` fail (empty when it passes).

    ``stats["max_row_points"]`` (the most points one row holds), when
    present, is checked against ``shots_per_revolution``.
    """
    failures = []
    if stats.get("input", 0) <= 0:
        return failures
    share = frame_fractions(stats)
    kept = stats.get("layer0", 0) + stats.get("extra_layers", 0) + stats.get("dropped", 0)
    checks = (
        ("min_layer0_fraction", share["layer0"], kept > 0 and share["layer0"] < gates.min_layer0_fraction,
         "share of the kept points in layer 0"),
        ("max_extra_fraction", share["extra"], share["extra"] > gates.max_extra_fraction,
         "share of the kept points in extra layers (colliding with a closer point)"),
        ("max_invalid_fraction", share["invalid"], share["invalid"] > gates.max_invalid_fraction,
         "share of invalid points (non-finite or zero range)"),
        ("max_outside_vertical_fov_fraction", share["outside_vertical_fov"],
         share["outside_vertical_fov"] > gates.max_outside_vertical_fov_fraction,
         "share of points outside the lasers' vertical field of view"),
    )
    for gate, measured, failed, what in checks:
        if failed:
            failures.append(GateFailure(gate, measured, getattr(gates, gate), what))
    fullest = stats.get("max_row_points")
    if fullest is not None and shots_per_revolution:
        fill = fullest / shots_per_revolution
        if fill > gates.max_row_fill:
            failures.append(GateFailure("max_row_fill", fill, gates.max_row_fill,
                                        f"points in the fullest row over the {shots_per_revolution} shots per revolution"))
    return failures


def max_row_points(image) -> int:
    """The most points any row of an assembled image keeps (all layers), from its per-point rows."""
    if image.point_row is None:
        return 0
    rows = image.point_row[image.point_row >= 0]  # every point given a row, over a --layers cap too
    counts = np.bincount(rows, minlength=image.height)
    return int(counts.max()) if len(counts) else 0


def measured_shot_grid(intrinsics) -> int | None:
    """The intrinsics' shots per revolution when measured (None for an estimate's placeholder grid)."""
    diagnostics = intrinsics.diagnostics or {}
    if diagnostics.get("method") in ("hough", "ring") and "azimuth_steps_score" not in diagnostics:
        return None
    return int(intrinsics.azimuth_steps)
