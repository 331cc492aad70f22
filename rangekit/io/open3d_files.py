"""Point-cloud files read through open3d (``.pcd``, ``.ply``): its import, with the message users need when it fails."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import InputError


def read_open3d_cloud(path: Path) -> Any:
    """``open3d.t.io.read_point_cloud(path)``: a tensor point cloud with every field the file has.

    open3d is imported here, on first use, so other inputs never load its
    native libraries; an ``InputError`` naming ``path`` when it cannot load
    (they need e.g. the system's libusb-1.0) or the file is empty.
    """
    try:
        import open3d as o3d
    except (ImportError, OSError) as exc:
        raise InputError(
            f"reading {path.suffix} needs open3d, which failed to load ({exc}); its native libraries need the "
            "system package libusb-1.0-0 (Debian/Ubuntu: apt-get install libusb-1.0-0)",
            path,
        ) from None
    if path.stat().st_size == 0:
        raise InputError("the file is empty (0 bytes)", path)
    return o3d.t.io.read_point_cloud(str(path))
