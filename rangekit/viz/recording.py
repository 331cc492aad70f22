"""Where a view goes: an .rrd file (atomically), a running viewer, or a viewer started here."""
from __future__ import annotations

import os
import sys
import uuid
from dataclasses import replace
from pathlib import Path

import rerun as rr

from ..errors import ConfigError
from .content import RcdOverlay, ViewContent
from .loggers import choose_rcd_pixels, log_content

APPLICATION_ID = "rangekit"


def new_recording(name: str) -> rr.RecordingStream:
    """A recording whose id is derived from ``name`` (same source and frame, same id)."""
    rid = uuid.uuid5(uuid.NAMESPACE_URL, f"rangekit:{name}")
    return rr.RecordingStream(APPLICATION_ID, recording_id=rid)


def connect_url(address: str) -> str:
    """A Rerun gRPC URL from ``HOST:PORT`` or a full ``rerun+http://.../proxy`` URL."""
    if "://" in address:
        return address
    if ":" not in address:
        raise ConfigError(f"--connect expects HOST:PORT (e.g. 127.0.0.1:9876) or a rerun+http:// URL, got {address!r}")
    return f"rerun+http://{address}/proxy"


def save_recording(content: ViewContent, path: str | Path, overlay: RcdOverlay | None = None) -> Path:
    """Log ``content`` into an .rrd file at ``path``, atomically (written beside, then renamed).

    Missing folders of ``path`` are created, as every rangekit output option does.
    """
    path = Path(path)
    if path.suffix != ".rrd":
        raise ConfigError(f"a Rerun recording file must end in .rrd, got {path.name!r}")
    if path.parent.exists() and not path.parent.is_dir():
        raise ConfigError(f"{path.parent} is a file, not a folder; pass a file name ending in .rrd in a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir():
        raise ConfigError(f"{path} is a folder; pass a file name ending in .rrd")
    overlay = resolve_overlay(content, overlay)
    partial = path.with_name(path.name + ".partial")
    rec = new_recording(content.title or str(path))
    try:
        rec.save(partial)
        log_content(rec, content, overlay)
        rec.flush()
        rec.disconnect()
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path


def require_display() -> None:
    """Raise a ``ConfigError`` saying what to do when a local viewer cannot open a window (Linux without X / Wayland)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError(
            "no display to open the Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are unset); pass --save FILE.rrd "
            "to write a recording and open it where there is a display with `rerun FILE.rrd`, or --connect HOST:PORT"
        )


def show_recording(
    content: ViewContent, overlay: RcdOverlay | None = None, connect: str | None = None, timeout_s: float = 20.0
) -> None:
    """Send ``content`` to a running viewer at ``connect`` (HOST:PORT or URL), or spawn a local Rerun viewer."""
    if not connect:
        require_display()
    overlay = resolve_overlay(content, overlay)
    rec = new_recording(content.title or "view")
    where = f"the Rerun viewer at {connect_url(connect)}" if connect else "a local Rerun viewer"
    try:
        if connect:
            rec.connect_grpc(connect_url(connect))
        else:
            rec.spawn()
        log_content(rec, content, overlay)
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as exc:  # rerun's errors for a missing viewer binary, display or server
        raise ConfigError(
            f"could not send to {where} ({str(exc).splitlines()[0]}); start one with `rerun`, or pass "
            "--save FILE.rrd to write a recording and open it later with `rerun FILE.rrd`"
        ) from None


def resolve_overlay(content: ViewContent, overlay: RcdOverlay | None) -> RcdOverlay | None:
    """The overlay with its pixels chosen and checked (before any recording is opened)."""
    if overlay is None or content.tensor is None or content.mask is None:
        return overlay
    return replace(overlay, pixels=choose_rcd_pixels(content.tensor, content.mask, overlay))
