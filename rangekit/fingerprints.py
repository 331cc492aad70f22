"""Input fingerprints: the identity of the bytes a frame, or the sensor estimate, was made from.

An input is an :class:`InputSpan`: a file, or a byte range of one (a Waymo
record inside its segment). Its fingerprint records the file's size and
``mtime_ns`` and the sha256 of the span's bytes. Checking a fingerprint
costs one ``stat`` while size and mtime are unchanged; only a file whose
size or mtime moved is hashed again, and it counts as changed only when its
bytes did (a ``touch`` rewrites nothing). A missing file is an input too:
``{"missing": true}``, so a label file appearing later counts as a change.

Cost measured on KITTI scans (1.8 MB): sha256 1.2 ms + read 0.2 ms per scan
when converting (about 4 % of a frame's conversion), 3 us per file to check.
"""
from __future__ import annotations

import functools
import hashlib
import os
from stat import S_ISREG
from dataclasses import dataclass
from typing import Any

_BLOCK = 1 << 22


@dataclass(frozen=True)
class InputSpan:
    """``length`` bytes of ``path`` from ``offset`` (``length=None``: the whole file)."""

    path: str
    offset: int = 0
    length: int | None = None


def _span_sha256(span: InputSpan) -> str:
    digest = hashlib.sha256()
    with open(span.path, "rb") as f:
        f.seek(span.offset)
        left = span.length
        while left is None or left > 0:
            block = f.read(_BLOCK if left is None else min(_BLOCK, left))
            if not block:
                break
            digest.update(block)
            if left is not None:
                left -= len(block)
    return digest.hexdigest()


@functools.lru_cache(maxsize=32)
def _shared_span_sha256(span: InputSpan, size: int, mtime_ns: int, inode: int) -> str:
    """``_span_sha256`` once per span and file state in this process: for spans that several frames share."""
    return _span_sha256(span)


def fingerprint(span: InputSpan, shared: bool = False) -> dict[str, Any]:
    """``{path, offset, length, size, mtime_ns, sha256}`` of the span now (``missing`` when the file is not there,
    ``irregular`` when it is no regular file: a device or FIFO is never read).

    ``shared``: the span may be one that other frames read too (a Waymo v2 row group holds several
    frames); a span hashed before in this process, its file's size, mtime and inode unchanged, gives that
    hash again (the trust ``unchanged`` puts in size and mtime) instead of hashing its bytes once a frame.
    """
    entry: dict[str, Any] = {"path": span.path, "offset": span.offset, "length": span.length}
    try:
        stat = os.stat(span.path)
        if not S_ISREG(stat.st_mode):
            return {**entry, "irregular": True}
        if shared:
            sha = _shared_span_sha256(span, stat.st_size, stat.st_mtime_ns, stat.st_ino)
        else:
            sha = _span_sha256(span)
    except FileNotFoundError:
        return {**entry, "missing": True}
    return {**entry, "size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": sha}


def _same_span(stored: dict[str, Any], span: InputSpan) -> bool:
    return (stored.get("path"), stored.get("offset"), stored.get("length")) == (span.path, span.offset, span.length)


def unchanged(stored: dict[str, Any], span: InputSpan) -> bool:
    """Whether ``span`` still holds the bytes ``stored`` (a :func:`fingerprint`) describes."""
    if not isinstance(stored, dict) or not _same_span(stored, span):
        return False
    try:
        stat = os.stat(span.path)
    except FileNotFoundError:
        return bool(stored.get("missing"))
    if stored.get("missing") or not S_ISREG(stat.st_mode):
        return False
    if stat.st_size == stored.get("size") and stat.st_mtime_ns == stored.get("mtime_ns"):
        return True
    try:
        return _span_sha256(span) == stored.get("sha256")
    except OSError:
        return False


def all_unchanged(stored: list[dict[str, Any]] | None, spans: list[InputSpan]) -> bool:
    """Whether every span matches its stored fingerprint, in order (None or a length mismatch: no)."""
    if not isinstance(stored, list) or len(stored) != len(spans):
        return False
    return all(unchanged(s, span) for s, span in zip(stored, spans))


def recorded_span(stored: Any) -> InputSpan | None:
    """The span a stored fingerprint describes; None when the record is malformed (it is read from files)."""
    if not isinstance(stored, dict):
        return None
    offset, length = stored.get("offset") or 0, stored.get("length")
    if not isinstance(offset, int) or not (length is None or isinstance(length, int)):
        return None
    return InputSpan(str(stored.get("path")), offset, length)


def verify(stored: dict[str, Any]) -> str | None:
    """Hash a recorded input again, whatever its mtime: None when it matches, else what differs."""
    span = recorded_span(stored)
    if span is None:
        return f"malformed fingerprint (offset {stored.get('offset')!r}, length {stored.get('length')!r})"
    now = fingerprint(span)
    if now.get("irregular"):
        return "not a regular file (never read)"
    if stored.get("missing"):
        return None if now.get("missing") else "was missing when converted, exists now"
    if now.get("missing"):
        return "missing"
    if now["sha256"] != stored.get("sha256"):
        return f"content changed (sha256 {now['sha256'][:12]}... against {str(stored.get('sha256'))[:12]}... converted)"
    return None


def changed_inputs(manifest) -> list[str]:
    """Every recorded input of a shard manifest whose bytes differ now (``verify``), as ``path [frame]: what``."""
    recorded = [(fp, "sensor") for fp in manifest.source.get("sensor_inputs", [])]
    recorded += [(fp, frame.frame_id) for frame in manifest.frames for fp in frame.inputs]
    out = []
    for stored, owner in recorded:
        problem = verify(stored)
        if problem:
            out.append(f"{stored.get('path')} [{owner}]: {problem}")
    return out
