"""The reference RCD detector in PyTorch (the ``rangekit[torch]`` extra).

Nothing else in rangekit imports this package, so ``import rangekit`` and
every core module work without torch. ``sampler`` holds the bilinear sampler
of the range image (rows clamped, columns wrapped around the sweep),
``rcd_block`` the seed paper's range-conditioned dilated block, ``rpn`` the
small RCD region-proposal network, ``losses`` its focal and box losses and
``batch`` the step from collated shard items to tensors.
"""
from __future__ import annotations

try:
    import torch  # noqa: F401
except ImportError as error:  # pragma: no cover - exercised only without torch
    raise ImportError("rangekit.torch needs PyTorch: pip install 'rangekit[torch]'") from error

from .rcd_block import RCDBlock
from .sampler import sample_bilinear

__all__ = ["RCDBlock", "sample_bilinear"]
