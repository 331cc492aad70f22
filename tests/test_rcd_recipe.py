"""The RCD-RPN's training recipe: where its score heads start, and how its outputs are decoded for scoring."""
from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rangekit.box_iou import bev_iou  # noqa: E402
from rangekit.decode import detect  # noqa: E402
from rangekit.torch.rpn import RCDRPN, RPNConfig  # noqa: E402
from rangekit.torch.train import DetectConfig  # noqa: E402
from test_decode import one_pixel_outputs  # noqa: E402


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


def test_scoring_joins_the_fragments_of_one_object_and_keeps_neighbours_apart():
    """Two fragments of one car whose rough boxes overlap by BEV IoU 1/3 are one box; a car 0.4 m beside it stays apart.

    Same-object scores below the threshold split an object into groups (here
    all 0: every pixel its own group); each group still regresses the whole
    object, roughly. At ``merge_iou`` 0.5 each fragment was a false positive
    (memorisation run: the pedestrian's AP 0.5, Car 0.877).
    """
    ahead = [21.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0]  # the car at x = 20 m, regressed 1 m long ...
    behind = [19.0, 0.0, 0.0, 4.0, 1.8, 1.5, 0.0]  # ... and 1 m short
    beside = [20.0, 2.2, 0.0, 4.0, 1.8, 1.5, 0.0]  # another car, a 0.4 m gap away
    np.testing.assert_allclose(bev_iou(np.array([ahead]), np.array([behind, beside])), [[1 / 3, 0.0]], atol=1e-6)
    outputs, image, mask = one_pixel_outputs([ahead, behind, beside], [0.9, 0.8, 0.7])
    config = {**asdict(DetectConfig()), "min_pixels": 1}
    found = detect(outputs, image, mask, full_sweep=False, **config)
    np.testing.assert_allclose(found["boxes"][:, :2], [[20.0 + 0.1 / 1.7, 0.0], [20.0, 2.2]], atol=1e-5)
    np.testing.assert_allclose(found["scores"], [0.85, 0.7], atol=1e-6)
    split = detect(outputs, image, mask, full_sweep=False, **{**config, "merge_iou": 0.5})
    assert len(split["boxes"]) == 3


def test_scoring_normalises_each_frame_as_training_does():
    """After training steps on frames of other statistics, the scoring outputs of a frame are its training outputs.

    Trained a frame per step, BatchNorm scored with running averages over the
    last frames instead of the frame's own statistics, which lost what training
    had learnt (memorisation run, seed 1: Car BEV AP 0.694 against 1.0).
    """
    torch.manual_seed(0)
    model = RCDRPN(RPNConfig(5, 3, 2 * math.pi / 256, 0.01, True, rcd_channels=4, widths=(8, 8, 8)))
    optimiser = torch.optim.SGD(model.parameters(), lr=0.01)
    model.train()
    for scale in (0.5, 3.0, 10.0):  # frames whose feature statistics differ from the one scored below
        out = model(scale * torch.rand(1, 5, 16, 256), 5.0 + 40.0 * torch.rand(1, 16, 256))
        optimiser.zero_grad()
        sum(value.mean() for value in out.values()).backward()
        optimiser.step()
    features, range_m = torch.rand(1, 5, 16, 256), 5.0 + 40.0 * torch.rand(1, 16, 256)
    with torch.no_grad():
        training = model.train()(features, range_m)
        scoring = model.eval()(features, range_m)
    for name, value in training.items():
        torch.testing.assert_close(scoring[name], value, rtol=0, atol=1e-5, msg=name)
