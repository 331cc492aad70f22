"""LaserIntrinsics: the sensor model of a spinning multi-laser LiDAR.

Sensor frame: x forward, y left, z up, metres. Laser l sits at height
``height[l]`` (m) and fires at ``inclination[l]`` (rad above the horizontal),
so a return at horizontal distance d = hypot(x, y) satisfies
z = height[l] + d * tan(inclination[l]). Rows are ordered so row 0 is the
highest beam.

Azimuth: the head fires ``azimuth_steps`` shots per revolution; laser l's
shots leave at azimuths ``azimuth_offset[l] + k * 2 pi / azimuth_steps``
(rad, counter-clockwise from +x). A laser's emitter may sit
``horizontal_offset[l]`` metres to the left of its beam (Velodyne's
"horizontal offset correction"), which shifts a return's azimuth seen from
the spin axis by asin(horizontal_offset / d).

``assign`` maps points to (row, column) in the image conventions of
:mod:`rangekit.conventions`; ``unproject`` maps pixels and ranges back to
points. Estimate the intrinsics with :func:`rangekit.estimate_intrinsics`.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import write_atomic
from .conventions import TWO_PI, column_to_azimuth
from .errors import ConfigError, InputError

PRIOR_FLAGS = ("seeded", "height-curve", "height-prior")
"""Per-laser flags of the Hough estimator that say a laser's geometry came partly from a prior."""
_LUT_MIN_DISTANCE = 0.5
"""Points nearer than this (m, horizontal) skip the row lookup table and are solved exactly."""
_LUT_S_BINS = 256
_LUT_Q_STEP = 2.5e-4
"""Lookup-table cell size along z / d (about 0.25 mrad)."""
_LUT_Q_LIMIT = 2.0
"""The table spans z / d within +-this (63 degrees); steeper points are solved exactly (beams reaching down to
-90 degrees, as Waymo's short-range lidars', would need a table of millions of cells)."""


@dataclass
class LaserIntrinsics:
    """Per-laser inclination (rad), height (m), azimuth offset (rad), horizontal offset (m); shots per revolution."""

    inclination: np.ndarray
    height: np.ndarray
    azimuth_offset: np.ndarray | None = None
    azimuth_steps: int = 2048
    diagnostics: dict = field(default_factory=dict)
    horizontal_offset: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.inclination = np.asarray(self.inclination, dtype=np.float64).reshape(-1)
        self.height = np.asarray(self.height, dtype=np.float64).reshape(-1)
        n = len(self.inclination)
        if self.azimuth_offset is None:
            self.azimuth_offset = np.zeros(n)
        if self.horizontal_offset is None:
            self.horizontal_offset = np.zeros(n)
        self.azimuth_offset = np.asarray(self.azimuth_offset, dtype=np.float64).reshape(-1)
        self.horizontal_offset = np.asarray(self.horizontal_offset, dtype=np.float64).reshape(-1)
        if n == 0:
            raise ConfigError("LaserIntrinsics: needs at least one laser")
        if not (len(self.height) == len(self.azimuth_offset) == len(self.horizontal_offset) == n):
            raise ConfigError(
                "LaserIntrinsics: inclination, height, azimuth_offset and horizontal_offset need one entry per laser"
            )
        values = np.concatenate([self.inclination, self.height, self.azimuth_offset, self.horizontal_offset])
        if not np.all(np.isfinite(values)):
            raise ConfigError("LaserIntrinsics: every value must be finite")
        if np.any(np.abs(self.inclination) >= math.pi / 2):
            raise ConfigError("LaserIntrinsics: inclinations are radians strictly between -pi/2 and pi/2")
        if n > 1 and np.any(np.diff(self.inclination) > 0):
            raise ConfigError("LaserIntrinsics: rows must be ordered highest beam first (inclination decreasing)")
        self.azimuth_steps = int(self.azimuth_steps)
        if self.azimuth_steps < 1:
            raise ConfigError(f"LaserIntrinsics: azimuth_steps must be positive, got {self.azimuth_steps}")
        self._lut: tuple[bytes, RowTable] | None = None

    @property
    def num_lasers(self) -> int:
        return len(self.inclination)

    @property
    def azimuth_step(self) -> float:
        """Head rotation between two shots, radians."""
        return TWO_PI / self.azimuth_steps

    def column_shift(self) -> np.ndarray:
        """Per-laser azimuth (rad, in (-half a shot, half a shot]) added before binning columns.

        It moves each laser's shots onto the centres of the columns of a
        ``azimuth_steps``-wide image, so at that native width every shot has a
        column of its own; columns still follow the measured azimuth.
        """
        step = self.azimuth_step
        centre = math.pi - 0.5 * step  # a column centre of the native grid
        # In (-step/2, step/2]: a shot at azimuth 0 (zero offsets) lands in column W/2, one at +pi in column 0.
        return 0.5 * step - np.mod(0.5 * step - (self.azimuth_offset - centre), step)

    # ----------------------------------------------------------------- assign
    def assign(self, points: np.ndarray, width: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Laser row and azimuth column of each point of (N, >=3) ``points`` (sensor frame, m).

        The row is the laser with the smallest reconstruction error, the
        inclination error |atan2(z - height[l], d) - inclination[l]| seen from
        that laser's own origin (a lookup table on (1/d, z/d) settles almost
        every point; the rest are solved exactly). The column bins the
        point's firing azimuth (its azimuth less the horizontal-offset shift
        and the laser's ``column_shift``) into ``width`` columns as
        :mod:`rangekit.conventions` lays them out. Returns (row, col) int32.
        Points with non-finite coordinates get arbitrary in-range pixels:
        drop them first (``read_velodyne`` refuses them).
        """
        width = int(width)
        if width < 1:
            raise ConfigError(f"assign: width must be a positive number of columns, got {width}")
        x, y, z, inv_d, q = _coordinates(points, "assign")
        row = self._table().rows(inv_d, q, z, self)
        return row, self._columns(x, y, inv_d, row, width)

    def columns(self, points: np.ndarray, row: np.ndarray, width: int = 2048) -> np.ndarray:
        """Azimuth column (int32) of each point of (N, >=3) ``points`` fired by laser ``row`` (N,): the column
        half of :meth:`assign`, for points whose laser is known (an input's ring column)."""
        width = int(width)
        if width < 1:
            raise ConfigError(f"columns: width must be a positive number of columns, got {width}")
        x, y, _, inv_d, _ = _coordinates(points, "columns")
        return self._columns(x, y, inv_d, np.asarray(row, dtype=np.int32), width)

    def rows(self, points: np.ndarray) -> np.ndarray:
        """Laser row (int32) of each point of (N, >=3) ``points``: the row half of :meth:`assign`."""
        _, _, z, inv_d, q = _coordinates(points, "rows")
        return self._table().rows(inv_d, q, z, self)

    def _table(self) -> "RowTable":
        key = self.inclination.tobytes() + self.height.tobytes()
        if self._lut is None or self._lut[0] != key:
            self._lut = (key, RowTable.build(self))
        return self._lut[1]

    def _columns(self, x: np.ndarray, y: np.ndarray, inv_d: np.ndarray, row: np.ndarray, width: int) -> np.ndarray:
        azimuth = np.arctan2(y, x)
        shift = self.column_shift().astype(azimuth.dtype)
        if np.any(self.horizontal_offset):
            # asin(r / d) to third order: exact to 1e-7 rad for r / d < 0.1.
            rs = np.take(self.horizontal_offset.astype(azimuth.dtype), row) * np.nan_to_num(inv_d, posinf=0.0)
            azimuth = azimuth - rs * (1.0 + rs * rs * (1.0 / 6.0))
        u = (math.pi - azimuth + np.take(shift, row)) * (width / TWO_PI)
        with np.errstate(invalid="ignore"):
            col = np.floor(u).astype(np.int32)
        col %= width
        return col

    def reconstruction_error(self, points: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Inclination error (rad) of each point against its laser ``row`` (float64)."""
        xyz = np.asarray(points, dtype=np.float64)
        d = np.hypot(xyz[:, 0], xyz[:, 1])
        row = np.asarray(row)
        return np.abs(np.arctan2(xyz[:, 2] - self.height[row], d) - self.inclination[row])

    # -------------------------------------------------------------- unproject
    def unproject(self, row: np.ndarray, col: np.ndarray, range_: np.ndarray, width: int = 2048) -> np.ndarray:
        """Points (N, 3) float64, sensor frame, of pixels (row, col) of a ``width``-wide image.

        ``range_`` is each return's distance from the sensor origin (m), as a
        range image's ``range`` channel holds it. The point lies on laser
        ``row``'s beam (its origin at ``height`` and ``horizontal_offset``)
        at the azimuth of the column's centre (plus the laser's
        ``column_shift``), at distance ``range_`` from the origin.
        """
        row = np.asarray(row, dtype=np.int64)
        col = np.asarray(col, dtype=np.int64)
        rng = np.asarray(range_, dtype=np.float64)
        if np.any((row < 0) | (row >= self.num_lasers)):
            raise InputError(f"unproject: rows must lie in [0, {self.num_lasers})")
        if np.any((col < 0) | (col >= width)):
            raise InputError(f"unproject: columns must lie in [0, {width})")
        beta = column_to_azimuth(col, width) + self.column_shift()[row]
        inc, h, r = self.inclination[row], self.height[row], self.horizontal_offset[row]
        sin_i, cos_i = np.sin(inc), np.cos(inc)
        # Origin O = (-r sin b, r cos b, h), direction u; |O + t u| = range, O . u = h sin i.
        with np.errstate(invalid="ignore"):
            t = -h * sin_i + np.sqrt(np.maximum((h * sin_i) ** 2 - (r * r + h * h) + rng * rng, 0.0))
        cb, sb = np.cos(beta), np.sin(beta)
        dxy = t * cos_i
        return np.stack([dxy * cb - r * sb, dxy * sb + r * cb, h + t * sin_i], axis=1)

    # ----------------------------------------------------------- serialising
    def to_dict(self) -> dict:
        return {
            "num_lasers": self.num_lasers,
            "azimuth_steps": int(self.azimuth_steps),
            "inclination": [float(v) for v in self.inclination],
            "height": [float(v) for v in self.height],
            "azimuth_offset": [float(v) for v in self.azimuth_offset],
            "horizontal_offset": [float(v) for v in self.horizontal_offset],
            "diagnostics": self.diagnostics,
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> "LaserIntrinsics":
        try:
            intrinsics = cls(
                inclination=data["inclination"],
                height=data["height"],
                azimuth_offset=data.get("azimuth_offset"),
                azimuth_steps=int(data.get("azimuth_steps", 2048)),
                diagnostics=data.get("diagnostics", {}),
                horizontal_offset=data.get("horizontal_offset"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a LaserIntrinsics description: {exc}", source) from None
        if "num_lasers" in data and int(data["num_lasers"]) != intrinsics.num_lasers:
            raise InputError(
                f"num_lasers says {data['num_lasers']} but {intrinsics.num_lasers} inclinations are listed", source
            )
        return intrinsics

    def to_json(self, path: str | Path | None = None) -> str:
        """Serialise to a JSON string; also write it (atomically) to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            write_atomic(path, text + "\n", make_parents=True)
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> "LaserIntrinsics":
        """Load from a JSON file path or a JSON string."""
        text = str(source)
        where = "<string>"
        if not text.lstrip().startswith("{"):
            path = Path(source)
            if not path.is_file():
                raise InputError("intrinsics file not found", path)
            text, where = path.read_text(), str(path)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"invalid JSON: {exc}", where) from None
        if not isinstance(data, dict):
            raise InputError("not a LaserIntrinsics description: the JSON is not an object", where)
        return cls.from_dict(data, where)

    # ---------------------------------------------------------------- report
    def report(self) -> str:
        """A per-laser text table: angles, heights and, when estimated, the diagnostics."""
        per = self.diagnostics.get("per_laser", {})
        head = f"{'row':>3} {'incl [deg]':>10} {'height [m]':>10} {'az off [deg]':>12} {'h.off [m]':>9}"
        extra = [k for k in ("points", "residual_rms_mm", "peak_strength") if k in per]
        head += "".join(f" {k:>15}" for k in extra) + ("  flags" if "flags" in per else "")
        lines = [repr(self), head]
        for i in range(self.num_lasers):
            line = (
                f"{i:>3} {math.degrees(self.inclination[i]):>10.4f} {self.height[i]:>10.4f} "
                f"{math.degrees(self.azimuth_offset[i]):>12.4f} {self.horizontal_offset[i]:>9.4f}"
            )
            line += "".join(f" {_fmt(per[k][i]):>15}" for k in extra)
            if "flags" in per:
                line += "  " + (",".join(per["flags"][i]) or "ok")
            lines.append(line)
        for note in self.diagnostics.get("warnings", []):
            lines.append(f"warning: {note}")
        return "\n".join(lines)

    def prior_rows(self) -> dict[int, list[str]]:
        """Rows whose geometry the estimator took partly from a prior, with which: "seeded" (found by the
        height curve, no Hough peak), "height-curve" (height held on the found lasers' curve) or
        "height-prior" (height shrunk toward its emitter block's curve)."""
        flags = self.diagnostics.get("per_laser", {}).get("flags", [])
        return {i: [p for p in f if p in PRIOR_FLAGS] for i, f in enumerate(flags) if any(p in PRIOR_FLAGS for p in f)}

    def low_confidence_rows(self) -> list[int]:
        """Rows the estimator flagged (weak or merged peak, few points, short distance span)."""
        flags = self.diagnostics.get("per_laser", {}).get("flags", [])
        return [i for i, f in enumerate(flags) if f]

    def __repr__(self) -> str:
        deg = np.degrees(self.inclination)
        text = (
            f"LaserIntrinsics({self.num_lasers} lasers, inclination {deg.max():+.2f}..{deg.min():+.2f} deg, "
            f"height {self.height.min():.3f}..{self.height.max():.3f} m, azimuth_steps={self.azimuth_steps}"
        )
        if self.diagnostics:
            n_low = len(self.low_confidence_rows())
            text += f", estimated from {self.diagnostics.get('num_points', '?')} points"
            text += f", {n_low} low-confidence" if n_low else ""
        return text + ")"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LaserIntrinsics):
            return NotImplemented
        return (
            self.azimuth_steps == other.azimuth_steps
            and np.array_equal(self.inclination, other.inclination)
            and np.array_equal(self.height, other.height)
            and np.array_equal(self.azimuth_offset, other.azimuth_offset)
            and np.array_equal(self.horizontal_offset, other.horizontal_offset)
        )


def _coordinates(points: np.ndarray, caller: str) -> tuple[np.ndarray, ...]:
    """x, y, z, 1 / hypot(x, y) and z / hypot(x, y) of (N, >=3) points (float32 stays float32)."""
    xyz = np.asarray(points)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise InputError(f"{caller}: points must be an (N, >=3) array, got shape {xyz.shape}")
    dtype = np.float32 if xyz.dtype == np.float32 else np.float64
    x, y, z = (np.ascontiguousarray(xyz[:, k], dtype=dtype) for k in range(3))
    # A point too far for float32 squares (|x| > 1.8e19 m) gets inv_d = 0: it lies at infinity, no warning.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_d = 1.0 / np.sqrt(x * x + y * y)
        q = z * inv_d
    return x, y, z, inv_d, q


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


@dataclass
class RowTable:
    """Lookup table from (1/d, z/d) cells to the laser row of least error.

    ``label[i, j]`` is the row for cell (i, j) when every corner of the cell
    picks the same laser, else -1 (the points there are solved exactly among
    rows ``lo..hi``). Errors at the corners use z/d distance, which orders
    neighbouring lasers as the inclination error does.
    """

    label: np.ndarray  # (S, Q) int16, -1 where ambiguous
    lo: np.ndarray  # (S, Q) int16
    hi: np.ndarray  # (S, Q) int16
    s_scale: float
    q0: float
    q_scale: float
    level: bool = False
    """Every laser at height 0 (then the lines do not depend on 1/d)."""
    below: tuple[int, int] | None = None
    above: tuple[int, int] | None = None
    """Rows (lo, hi) to solve among for points beyond the table's lower / upper z/d edge, where the table stops
    at +-_LUT_Q_LIMIT short of some lasers: those lasers and one more row each side. None: every row."""

    @classmethod
    def build(cls, intr: LaserIntrinsics, s_bins: int = _LUT_S_BINS, q_step: float = _LUT_Q_STEP) -> "RowTable":
        """Table for ``intr`` with ``s_bins`` cells in 1/d over [0, 1/_LUT_MIN_DISTANCE] and ``q_step`` in z/d."""
        tan_i = np.tan(intr.inclination)
        s_max = 1.0 / _LUT_MIN_DISTANCE
        s_edges = np.linspace(0.0, s_max, s_bins + 1)
        line_q = tan_i[None, :] + intr.height[None, :] * s_edges[:, None]  # (S+1, L)
        margin = 0.02
        q0 = max(float(line_q.min()) - margin, -_LUT_Q_LIMIT)
        q1 = min(float(line_q.max()) + margin, _LUT_Q_LIMIT)
        n_q = int(math.ceil((q1 - q0) / q_step))
        q_edges = q0 + np.arange(n_q + 1) * q_step
        corner = _nearest_line(line_q, q_edges).astype(np.int16)  # (S+1, Q+1); the corner min / max run on 16 bits
        c00, c01, c10, c11 = corner[:-1, :-1], corner[:-1, 1:], corner[1:, :-1], corner[1:, 1:]
        lo = np.minimum(np.minimum(c00, c01), np.minimum(c10, c11))
        hi = np.maximum(np.maximum(c00, c01), np.maximum(c10, c11))
        label = np.where(lo == hi, lo, -1)
        clipped_below = float(line_q.min()) - margin < -_LUT_Q_LIMIT
        clipped_above = float(line_q.max()) + margin > _LUT_Q_LIMIT
        return cls(
            level=not np.any(intr.height),
            below=_rows_around(line_q.min(axis=0) < q0 + margin) if clipped_below else None,
            above=_rows_around(line_q.max(axis=0) > q1 - margin) if clipped_above else None,
            label=label.astype(np.int16),
            lo=lo.astype(np.int16),
            hi=hi.astype(np.int16),
            s_scale=s_bins / s_max,
            q0=q0,
            q_scale=1.0 / q_step,
        )

    def rows(self, inv_d: np.ndarray, q: np.ndarray, z: np.ndarray, intr: LaserIntrinsics) -> np.ndarray:
        n_s, n_q = self.label.shape
        with np.errstate(invalid="ignore"):  # inf / nan -> garbage, marked outside below
            si = (inv_d * self.s_scale).astype(np.int32)
            qi = ((q - self.q0) * self.q_scale).astype(np.int32)
        if self.level:  # every laser at height 0: the row depends on z / d alone, near points use the table too
            np.minimum(si, n_s - 1, out=si, where=np.isfinite(inv_d))
        inside = (si >= 0) & (si < n_s) & (qi >= 0) & (qi < n_q)
        flat = si * n_q + qi
        flat[~inside] = 0
        row = np.take(self.label.reshape(-1), flat).astype(np.int32)
        row[~inside] = -2
        todo = np.flatnonzero(row < 0)
        if len(todo):
            row[todo] = self._solve(todo, flat, inside, inv_d, z, intr, si, qi)
        return row

    def _solve(self, todo, flat, inside, inv_d, z, intr: LaserIntrinsics, si, qi) -> np.ndarray:
        """Exact least-error rows for the points in ambiguous cells or outside the table."""
        cells = flat[todo]
        lo = np.where(inside[todo], np.take(self.lo.reshape(-1), cells), 0).astype(np.int64)
        hi = np.where(inside[todo], np.take(self.hi.reshape(-1), cells), intr.num_lasers - 1).astype(np.int64)
        n_s, n_q = self.label.shape
        within_s = (si[todo] >= 0) & (si[todo] < n_s) & ~inside[todo]
        for bounds, beyond in ((self.below, qi[todo] < 0), (self.above, qi[todo] >= n_q)):
            if bounds is not None:
                lo[within_s & beyond], hi[within_s & beyond] = bounds
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(np.isfinite(inv_d[todo]), 1.0 / inv_d[todo].astype(np.float64), 0.0)
        zz = z[todo].astype(np.float64)
        # Visit candidates lo, lo + 1, ... only for the points whose range reaches that far.
        span = hi - lo
        order = np.argsort(-span, kind="stable")
        lo, span, d, zz = lo[order], span[order], d[order], zz[order]
        reach = np.searchsorted(-span, -np.arange(int(span[0]) + 1), side="right")  # points with span >= k
        best = lo.copy()
        best_err = np.full(len(todo), np.inf)
        for k, n in enumerate(reach):
            cand = lo[:n] + k
            err = np.abs(np.arctan2(zz[:n] - intr.height[cand], d[:n]) - intr.inclination[cand])
            better = err < best_err[:n]
            best[:n][better] = cand[better]
            best_err[:n][better] = err[better]
        out = np.empty(len(todo), dtype=np.int32)
        out[order] = best
        return out


def _rows_around(lasers: np.ndarray) -> tuple[int, int]:
    """(first - 1, last + 1) of the rows where ``lasers`` is True, within the rows."""
    rows = np.flatnonzero(lasers)
    return max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 1, len(lasers) - 1)


def _nearest_line(line_q: np.ndarray, q_edges: np.ndarray) -> np.ndarray:
    """For each s row of ``line_q`` (S, L), the laser whose z/d is nearest each value of ``q_edges``."""
    n_s, n_l = line_q.shape
    order = np.argsort(line_q, axis=1, kind="stable")
    sorted_q = np.take_along_axis(line_q, order, axis=1)
    if n_l == 1:
        return np.zeros((n_s, len(q_edges)), dtype=np.int64)
    mids = 0.5 * (sorted_q[:, 1:] + sorted_q[:, :-1])  # (S, L-1), increasing per row
    # One global search: offset each row so the rows stay sorted end to end. Each edge's rank is how many
    # midpoints lie below it, counted from the places of the few midpoints among the many edges.
    span = float(max(q_edges[-1], mids.max()) - min(q_edges[0], mids.min())) + 1.0
    offsets = np.arange(n_s)[:, None] * span
    edges = (q_edges[None, :] + offsets).reshape(-1)
    placed = np.searchsorted(edges, (mids + offsets).reshape(-1), side="right")
    below = np.cumsum(np.bincount(placed, minlength=len(edges) + 1)[:-1]).reshape(n_s, len(q_edges))
    # below counts the earlier rows' n_l - 1 midpoints each: rank + row * n_l is below + row, an index of order
    return np.take(order, below + np.arange(n_s)[:, None])
