"""The seed paper's RPN losses on rangekit's per-pixel targets (docs/targets.md).

- Focal loss (gamma = 2) over the class scores and the top / left same-object
  scores, summed over the pixels that have a target and divided by |P|, the
  image's valid pixels (``target/num_valid``). Class targets: one-hot of
  ``target/class`` over ids 1..C (background: all 0); ignore (-1) and empty
  pixels are left out. Same-object targets: ``top_same`` / ``left_same``
  where they are 0 or 1 (-1: no neighbour, left out).
- Box loss: smooth-L1 on the box code (:func:`rangekit.torch.rpn.encode_box`)
  of every pixel of a training-class box, weighted by 1 / n_i
  (``target/n_points``) and divided by the number of such boxes, so each box
  counts once whatever its size. (The paper uses PointRCNN's bin loss; this
  smooth-L1 variant is the default and only box loss here.)
"""
from __future__ import annotations

import torch
from torch import nn

from ..targets import (MASK, TARGET_BOX_RELATIVE, TARGET_CLASS, TARGET_LEFT_SAME, TARGET_N_POINTS, TARGET_NUM_VALID,
                       TARGET_TOP_SAME)
from .rpn import encode_box

FOCAL_GAMMA = 2.0


def focal_loss_sum(logits: torch.Tensor, target: torch.Tensor, keep: torch.Tensor, gamma: float = FOCAL_GAMMA) -> torch.Tensor:
    """Sum over ``keep`` of the binary focal loss -(1 - p_t)^gamma log p_t (``target`` 0 / 1, same shape as ``logits``)."""
    target = target.to(logits.dtype)
    log_p = nn.functional.logsigmoid(logits)
    log_not_p = nn.functional.logsigmoid(-logits)
    log_pt = target * log_p + (1 - target) * log_not_p
    loss = -((1 - log_pt.exp()) ** gamma) * log_pt
    return (loss * keep.to(logits.dtype)).sum()


def rpn_losses(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], box_beta: float = 0.1,
               score_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """``{"class", "top", "left", "box", "total"}`` losses of a batch (mean over its images).

    ``total`` = ``score_weight`` * (class + top + left) + box; ``box_beta`` is the smooth-L1 knee.
    """
    cls = batch[TARGET_CLASS].long()
    valid = batch[MASK]
    num_valid = batch[TARGET_NUM_VALID].reshape(-1).clamp(min=1).to(outputs["box"].dtype)
    per_image = valid.shape[0]

    def normalised(total_per_image: torch.Tensor) -> torch.Tensor:
        return (total_per_image / num_valid).sum() / per_image

    num_classes = outputs["class_logits"].shape[1]
    ids = torch.arange(1, num_classes + 1, device=cls.device).view(1, -1, 1, 1)
    one_hot = cls.unsqueeze(1) == ids
    keep = (valid & (cls >= 0)).unsqueeze(1).expand_as(one_hot)
    losses = {"class": normalised(_per_image(focal_loss_sum, outputs["class_logits"], one_hot, keep))}
    for name, key in (("top", TARGET_TOP_SAME), ("left", TARGET_LEFT_SAME)):
        target = batch[key]
        losses[name] = normalised(_per_image(focal_loss_sum, outputs[f"{name}_logits"], target == 1, target >= 0))
    foreground = (cls >= 1) & valid
    weight = torch.where(foreground, 1.0 / batch[TARGET_N_POINTS].clamp(min=1).to(outputs["box"].dtype), 0.0)
    code = encode_box(batch[TARGET_BOX_RELATIVE])
    per_pixel = nn.functional.smooth_l1_loss(outputs["box"], code, beta=box_beta, reduction="none").sum(dim=1)
    boxes = weight.sum().clamp(min=1.0)  # sum of 1 / n_i over a box's pixels is 1: the number of boxes
    losses["box"] = (per_pixel * weight).sum() / boxes
    losses["total"] = score_weight * (losses["class"] + losses["top"] + losses["left"]) + losses["box"]
    return losses


def _per_image(loss_sum, logits: torch.Tensor, target: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    return torch.stack([loss_sum(logits[b], target[b], keep[b]) for b in range(logits.shape[0])])
