"""Shared test fixtures: where the real data lives, and how a missing copy is treated.

The real KITTI and Waymo files live in ``../shared/data`` beside the checkout
(or wherever ``RANGEKIT_SHARED_DATA`` points). A user's fresh clone has none:
there the tests that need them skip, saying why. CI sets
``RANGEKIT_REQUIRE_SHARED=1``, under which a missing file fails the test.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("RANGEKIT_SHARED_DATA", REPO.parent / "shared" / "data"))
FIXTURES = REPO / "fixtures"


def require_shared(relative: str) -> Path:
    """Path of ``relative`` under the shared data; skip (or fail under CI) when missing."""
    path = SHARED_DATA / relative
    if not path.exists():
        message = f"shared data {path} is missing (it lives in ../shared/data beside the checkout)"
        if os.environ.get("RANGEKIT_REQUIRE_SHARED") == "1":
            pytest.fail(message + " and RANGEKIT_REQUIRE_SHARED=1")
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The real KITTI object root with three training frames."""
    require_shared("kitti/training/velodyne/000000.bin")
    return SHARED_DATA / "kitti"


@pytest.fixture(scope="session")
def waymo_dir() -> Path:
    """The folder with the Waymo conformance segment and reference points."""
    require_shared("waymo/segment.tfrecord")
    require_shared("waymo/reference_points.npz")
    return SHARED_DATA / "waymo"
