"""Point-cloud files read through open3d (``.pcd``, ``.ply``): its import, and the checks open3d itself leaves out."""
from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .fields import FIELD_ALIASES


def load_open3d(path: Path) -> Any:
    """The ``open3d`` module, imported here on first use so other inputs never load its native libraries.

    An ``InputError`` naming ``path`` (the file that needed it) when it
    cannot load (its libraries need e.g. the system's libusb-1.0).
    """
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:
        raise InputError(
            f"reading {path.suffix} needs open3d, which failed to load ({exc}); its native libraries need the "
            "system package libusb-1.0-0 (Debian/Ubuntu: apt-get install libusb-1.0-0)",
            path,
        ) from None
    return o3d


def read_open3d_columns(path: Path) -> dict[str, np.ndarray]:
    """A PCD's or PLY's fields through open3d's tensor API (ascii, binary and binary_compressed PCD): ``x``,
    ``y``, ``z`` and every one-value field by its name, after the checks open3d leaves out (below)."""
    o3d = load_open3d(path)
    if path.stat().st_size == 0:
        raise InputError("the file is empty (0 bytes)", path)
    if path.suffix.lower() == ".ply":
        _require_ply_data(path)
        renamed = _ply_with_sized_types(path)
    else:
        renamed = _pcd_with_unique_fields(path) if path.suffix.lower() == ".pcd" else None
    if renamed is None:
        cloud = _open3d_read(o3d, path, path)
    else:
        with tempfile.TemporaryDirectory() as folder:
            copy = Path(folder) / f"renamed{path.suffix.lower()}"
            copy.write_bytes(renamed)
            cloud = _open3d_read(o3d, copy, path)
    if "positions" not in cloud.point:
        raise InputError(f"open3d read no points: not a {path.suffix[1:].upper()} point cloud, or a damaged one", path)
    columns: dict[str, np.ndarray] = {}
    for key in cloud.point:
        values = cloud.point[key].numpy()
        if key == "positions":
            columns.update(x=values[:, 0], y=values[:, 1], z=values[:, 2])
        elif values.ndim == 1 or values.shape[1] == 1:
            columns[key] = values.reshape(-1)
    return columns


def _open3d_read(o3d, file: Path, path: Path):
    """open3d's tensor point cloud of ``file``; an ``InputError`` naming ``path`` for a header open3d refuses
    (it raises RuntimeError: a field size or type it does not know, more points than memory holds)."""
    try:
        return o3d.t.io.read_point_cloud(str(file))
    except RuntimeError as exc:
        reason = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).split(": ")[-1].strip()
        raise InputError(f"open3d cannot read it: {reason}", path) from None


_PLY_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
                   "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
"""Bytes of each PLY property type."""


def _ply_header(path: Path) -> tuple[bytes, str, list[tuple[str, int, int | None]]] | None:
    """A PLY's header bytes, its format and its elements (name, count, bytes per item or None with a list
    property); None when there is no header to read (open3d refuses the file)."""
    with open(path, "rb") as stream:
        head = stream.read(_PCD_HEADER_BYTES)
    end = head.find(b"\nend_header")
    stop = head.find(b"\n", end + 1)
    if end < 0 or stop < 0:
        return None
    fmt, elements = "", []
    for words in (line.split() for line in head[:stop].decode("latin-1").splitlines()):
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:  # a count that is no number: open3d refuses the file
            elements.append([words[1], int(words[2]) if words[2].isdigit() else 0, 0])
        elif words[:1] == ["property"] and len(words) > 2 and elements:
            size = _PLY_TYPE_BYTES.get(words[1])
            if words[1] == "list" or size is None or elements[-1][2] is None:
                elements[-1][2] = None
            else:
                elements[-1][2] += size
    return head[: stop + 1], fmt, [tuple(e) for e in elements]


def _require_ply_data(path: Path) -> None:
    """An ``InputError`` when a PLY holds fewer vertices than its header describes (open3d only warns, and
    gives back the missing ones as zeros or garbage)."""
    header = _ply_header(path)
    if header is None:
        return
    head, fmt, elements = header
    vertices = next((count for name, count, _ in elements if name == "vertex"), 0)
    if fmt.startswith("binary") and all(size is not None for _, _, size in elements):
        expected = len(head) + sum(count * size for _, count, size in elements)
        if path.stat().st_size < expected:
            raise InputError(f"the file is truncated: its header describes {vertices} vertex records, "
                             f"{expected} bytes in all, the file has {path.stat().st_size}", path)
    elif fmt == "ascii" and [name for name, _, _ in elements[:1]] == ["vertex"]:
        rows = sum(1 for line in path.read_bytes()[len(head):].splitlines() if line.strip())
        if rows < vertices:
            raise InputError(f"the file is truncated: its header describes {vertices} vertex records, the file "
                             f"holds {rows} rows", path)


_PLY_RENAMED_TYPES = {"ushort": "uint16"}
"""A PLY type name open3d skips (with only a warning) -> the name of the same type it reads."""
_PLY_UNREAD_TYPES = ("char", "int8", "short", "int16", "uint", "uint32")
"""PLY types open3d's tensor reader skips under every name (it reads uint8, uint16, int32, float, double)."""


def _ply_with_sized_types(path: Path) -> bytes | None:
    """The PLY's bytes with ``ushort`` (plyfile's name of uint16) renamed ``uint16``, which open3d reads, or None
    when it has none; an ``InputError`` for a column rangekit reads in a type open3d skips under every name."""
    header = _ply_header(path)
    if header is None:
        return None
    head = header[0]
    lines, renamed = head.split(b"\n"), False
    for k, line in enumerate(lines):
        words = line.decode("latin-1").split()
        if words[:1] != ["property"] or len(words) != 3:
            continue
        if words[1] in _PLY_UNREAD_TYPES and words[2].lower() in FIELD_ALIASES:
            raise InputError(f"property {words[2]} is {words[1]}, a type open3d does not read (it reads uchar, "
                             "ushort, int, float, double); store it as one of those", path)
        if words[1] in _PLY_RENAMED_TYPES:
            lines[k] = f"property {_PLY_RENAMED_TYPES[words[1]]} {words[2]}".encode("latin-1")
            renamed = True
    return b"\n".join(lines) + path.read_bytes()[len(head):] if renamed else None


_PCD_HEADER_BYTES = 1 << 16
"""The most bytes of a PCD searched for its FIELDS line (a header is a few hundred)."""


def _pcd_with_unique_fields(path: Path) -> bytes | None:
    """The PCD's bytes with repeated field names made unique, or None when no name repeats.

    PCL pads its points with fields all named ``_`` (pcl::PointXYZI: ``x y z _ intensity _``), and open3d
    corrupts its heap on a repeated name. Each repeat after the first is renamed ``_K`` (K its place in the
    fields), which no reader takes; a repeated name of a column rangekit reads is an ``InputError``.
    """
    with open(path, "rb") as stream:
        head = stream.read(_PCD_HEADER_BYTES)
    lines = head.split(b"\n")
    data = next((k for k, text in enumerate(lines) if text.lstrip().upper().startswith(b"DATA")), 0)
    line = next((k for k, text in enumerate(lines[:data]) if text.lstrip().upper().startswith(b"FIELDS")), None)
    if line is None:  # no header (open3d refuses the file), or its FIELDS line past DATA
        return None
    names = [name.decode("latin-1") for name in lines[line].split()[1:]]
    if len(set(names)) == len(names):
        return None
    repeated = sorted({n for n in names if names.count(n) > 1 and n.lower() in FIELD_ALIASES})
    if repeated:
        raise InputError(f"the PCD names field{'s' if len(repeated) > 1 else ''} {', '.join(repeated)} more than once "
                         "(FIELDS line)", path)
    unique = [name if name not in names[:k] else f"_{k}" for k, name in enumerate(names)]
    if len(set(unique)) != len(unique):
        raise InputError(f"the PCD's field names repeat ({' '.join(names)})", path)
    lines[line] = " ".join(["FIELDS", *unique]).encode("latin-1")
    return b"\n".join(lines) + path.read_bytes()[len(head):]
