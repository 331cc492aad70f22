"""The RCD-RPN's training recipe: where its score heads start."""
from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from rangekit.torch.rpn import RCDRPN, RPNConfig  # noqa: E402


def test_untrained_score_heads_start_at_the_focal_loss_prior():
    """Class and same-object probabilities start near 0.01, not 0.5: nearly all their targets are 0.

    With the same-object head's bias at 0 its median probability was 0.5, and
    the focal loss of ~30 000 background pixels at 0.5 outweighed everything
    else at the start of training.
    """
    torch.manual_seed(0)
    model = RCDRPN(RPNConfig(5, 3, 2 * math.pi / 256, 0.01, True, rcd_channels=4, widths=(8, 8, 8))).eval()
    features = torch.rand(1, 5, 16, 256)
    range_m = 5.0 + 40.0 * torch.rand(1, 16, 256)
    with torch.no_grad():
        out = model(features, range_m)
    for name in ("class_logits", "top_logits", "left_logits"):
        assert float(torch.sigmoid(out[name]).median()) < 0.05, name
