"""WOD v2 component files: one ``<context_name>.parquet`` per component, read a row group at a time.

A v2 split folder (``training/``, ``validation/``, ...) holds one folder per
component (``lidar/``, ``lidar_box/``, ...) and in each one parquet file
per context (segment). :class:`ComponentFile` opens one of them, checks the
columns rangekit reads against the official v2 schema (names and arrow
types, from ``waymo_open_dataset.v2``'s component classes), and indexes its
rows by their keys (frame timestamp, laser) from the key columns alone.
Values are read with ``ParquetFile.read_row_group(i, columns=...)``: only
the row groups that hold a frame's rows and only the columns asked for;
the last row group read is kept, so that the frames sharing it (in file
order) decode it once.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ...errors import InputError
from ...fingerprints import InputSpan
from ..waymo.frame import FrameDecodeError
from .layout import EXPECTED, component_path

CONTEXT = "key.segment_context_name"
TIMESTAMP = "key.frame_timestamp_micros"
LASER = "key.laser_name"
KEY_TYPES: dict[str, pa.DataType] = {CONTEXT: pa.string(), TIMESTAMP: pa.int64(), LASER: pa.int8()}


@dataclass(frozen=True)
class Component:
    """One v2 component as rangekit reads it: its folder, the keys that index its rows, and its value columns.

    ``keys``: besides the context name, e.g. (timestamp, laser);
    ``columns``: value column -> the arrow type of the official schema.
    """

    name: str
    keys: tuple[str, ...]
    columns: dict[str, pa.DataType]


def _matrix(prefix: str) -> dict[str, pa.DataType]:
    """The ``values`` / ``shape`` columns of a v2 range image (``MatrixFloat`` counterpart)."""
    return {f"{prefix}.values": pa.list_(pa.float32()), f"{prefix}.shape": pa.list_(pa.int32(), 3)}


RETURN_COLUMNS = {1: "[LiDARComponent].range_image_return1", 2: "[LiDARComponent].range_image_return2"}
POSE_COLUMN = "[LiDARPoseComponent].range_image_return1"
CALIBRATION = "[LiDARCalibrationComponent]"
BOX = "[LiDARBoxComponent]"
WORLD_FROM_VEHICLE = "[VehiclePoseComponent].world_from_vehicle.transform"

LIDAR = Component("lidar", (TIMESTAMP, LASER), {**_matrix(RETURN_COLUMNS[1]), **_matrix(RETURN_COLUMNS[2])})
LIDAR_POSE = Component("lidar_pose", (TIMESTAMP, LASER), _matrix(POSE_COLUMN))
LIDAR_CALIBRATION = Component("lidar_calibration", (LASER,), {
    f"{CALIBRATION}.extrinsic.transform": pa.list_(pa.float64(), 16),
    f"{CALIBRATION}.beam_inclination.min": pa.float64(),
    f"{CALIBRATION}.beam_inclination.max": pa.float64(),
    f"{CALIBRATION}.beam_inclination.values": pa.list_(pa.float64()),
})
BOX_COLUMNS: dict[str, pa.DataType] = {
    "key.laser_object_id": pa.string(),
    **{f"{BOX}.box.{part}": pa.float64() for part in ("center.x", "center.y", "center.z", "size.x", "size.y", "size.z",
                                                       "heading")},
    f"{BOX}.type": pa.int8(),
    f"{BOX}.num_lidar_points_in_box": pa.int64(),
    f"{BOX}.num_top_lidar_points_in_box": pa.int64(),
    f"{BOX}.speed.x": pa.float64(),
    f"{BOX}.speed.y": pa.float64(),
    f"{BOX}.difficulty_level.detection": pa.int8(),
    f"{BOX}.difficulty_level.tracking": pa.int8(),
}
UNSET_AS_ZERO = frozenset(f"{BOX}.{name}" for name in ("num_top_lidar_points_in_box", "speed.x", "speed.y",
                                                        "difficulty_level.detection", "difficulty_level.tracking"))
"""Box columns whose nulls read as 0, as the unset proto fields they come from do in v1; nulls elsewhere are errors."""
LIDAR_BOX = Component("lidar_box", (TIMESTAMP,), BOX_COLUMNS)
VEHICLE_POSE = Component("vehicle_pose", (TIMESTAMP,), {WORLD_FROM_VEHICLE: pa.list_(pa.float64(), 16)})


@dataclass(frozen=True)
class RowLocation:
    """Row ``row`` of row group ``group`` of a component file."""

    group: int
    row: int


class ComponentFile:
    """Component ``component`` of context ``context_name`` in a v2 split folder, indexed by its keys.

    Opening reads the footer (schema, row groups) and the key columns only.
    ``rows`` maps each key tuple (``component.keys``, e.g. (timestamp,
    laser)) to its row locations: more than one is a duplicate the caller
    reports. Problems of the file as a whole (missing, not parquet, a column
    missing or of another type than the official schema's, rows of another
    context) are an ``InputError`` naming it.
    """

    def __init__(self, split_folder: Path, component: Component, context_name: str):
        self.component = component
        self.context_name = context_name
        self.split_folder = Path(split_folder)
        self.path = component_path(split_folder, component.name, context_name)
        if not self.path.is_file():
            raise InputError(f"missing component file: the {component.name} component of context {context_name} "
                             f"is not there (a v2 split folder holds {EXPECTED} with one <context_name>.parquet each)",
                             self.path)
        try:
            self.file = pq.ParquetFile(self.path, page_checksum_verification=True)  # where pages carry CRCs
        except (pa.ArrowException, OSError) as exc:
            raise InputError(f"not a readable parquet file ({exc})", self.path) from None
        self._check_schema()
        self.rows = self._index()
        self._groups: dict[int, list[int]] | None = None
        self._cached: tuple[tuple[int, tuple[str, ...]], pa.Table] | None = None

    def __reduce__(self):
        return ComponentFile, (self.split_folder, self.component, self.context_name)  # a copy opens the file again

    def _check_schema(self) -> None:
        schema = self.file.schema_arrow
        wanted = {CONTEXT: KEY_TYPES[CONTEXT], **{key: KEY_TYPES[key] for key in self.component.keys},
                  **self.component.columns}
        for name, expected in wanted.items():
            index = schema.get_field_index(name)
            if index < 0:
                raise InputError(f"{self.component.name} component has no column {name!r} (the official v2 schema's)",
                                 self.path)
            actual = schema.field(index).type
            if actual != expected:
                raise InputError(f"column {name!r} is {_type_name(actual)}, the official v2 schema has "
                                 f"{_type_name(expected)}", self.path)

    def _index(self) -> dict[tuple[int, ...], list[RowLocation]]:
        rows: dict[tuple[int, ...], list[RowLocation]] = {}
        for group in range(self.file.num_row_groups):
            table = self._read_group(group, (CONTEXT, *self.component.keys))
            contexts = table.column(CONTEXT)
            if contexts.null_count or not pc.all(pc.equal(contexts, self.context_name)).as_py():
                other = next((c for c in contexts.to_pylist() if c != self.context_name), None)
                raise InputError(f"holds rows of context {other!r}; a component file holds its own context "
                                 f"({self.context_name}) only", self.path)
            keys = []
            for key in self.component.keys:
                column = table.column(key)
                if column.null_count:
                    raise InputError(f"column {key!r} holds {column.null_count} nulls in row group {group}", self.path)
                keys.append(column.to_numpy().tolist())
            for row, key in enumerate(zip(*keys)):
                rows.setdefault(key, []).append(RowLocation(group, row))
        return rows

    def _read_group(self, group: int, columns: Sequence[str], record: str | None = None) -> pa.Table:
        try:
            return self.file.read_row_group(group, columns=list(columns))
        except (pa.ArrowException, OSError) as exc:
            raise InputError(f"row group {group} does not read ({exc})", self.path, record) from None

    def table(self, group: int, columns: tuple[str, ...], record: str | None = None) -> pa.Table:
        """Columns ``columns`` of row group ``group``; the last one read is kept for the next call. A row group
        that does not read (a corrupt page, a page CRC that does not match) is an ``InputError`` naming
        ``record`` (the frame that needed it)."""
        key = (group, columns)
        if self._cached is None or self._cached[0] != key:
            self._cached = None  # let the old table go before reading the next
            self._cached = (key, self._read_group(group, columns, record))
        return self._cached[1]

    def groups_of(self, timestamp: int) -> list[int]:
        """The row groups holding rows of frame ``timestamp`` (the first key), in file order."""
        if self._groups is None:
            groups: dict[int, set[int]] = {}
            for key, locations in self.rows.items():
                groups.setdefault(key[0], set()).update(location.group for location in locations)
            self._groups = {timestamp: sorted(found) for timestamp, found in groups.items()}
        return self._groups.get(timestamp, [])

    def group_span(self, group: int) -> InputSpan:
        """The bytes of row group ``group`` (all its column chunks, contiguous in the file)."""
        metadata = self.file.metadata.row_group(group)
        starts, ends = [], []
        for i in range(metadata.num_columns):
            chunk = metadata.column(i)
            start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
            starts.append(start)
            ends.append(start + chunk.total_compressed_size)
        return InputSpan(str(self.path), min(starts), max(ends) - min(starts))

    def close(self) -> None:
        self._cached = None
        self.file.close()


def _type_name(kind: pa.DataType) -> str:
    """An arrow type as text without list element names (``list<float>``: files say ``element``, pyarrow ``item``)."""
    return str(kind).replace("element: ", "").replace("item: ", "")


def list_values(column: pa.ChunkedArray, row: int, what: str) -> np.ndarray | None:
    """Row ``row`` of a list column as a read-only numpy view (None for a null row); a ``FrameDecodeError``
    naming ``what`` when it holds nulls."""
    for chunk in column.chunks:
        if row < len(chunk):
            scalar = chunk[row]
            if not scalar.is_valid:
                return None
            values = scalar.values
            if values.null_count:
                raise FrameDecodeError(f"{what} holds {values.null_count} null values")
            return values.to_numpy(zero_copy_only=True)
        row -= len(chunk)
    raise IndexError(row)


def scalar_values(column: pa.ChunkedArray, rows: Sequence[int], what: str, null: float | int | None = None) -> np.ndarray:
    """Rows ``rows`` of a primitive column as numpy; nulls become ``null``, or (``null=None``) a ``FrameDecodeError``."""
    taken = column.take(pa.array(rows, type=pa.int64())) if len(rows) else column.slice(0, 0)
    if taken.null_count:
        if null is None:
            raise FrameDecodeError(f"{what} is null in {taken.null_count} rows")
        taken = pc.fill_null(taken, null)
    return taken.to_numpy()
