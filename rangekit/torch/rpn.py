"""A small RCD region-proposal network: RCD blocks at the input, a column-downsampling backbone, four heads.

Input (B, F, H, W) features (:mod:`rangekit.torch.batch`) and (B, H, W)
range (m). Two or more RCD blocks with different initial lambda read the
input; their outputs, concatenated with the input, go through a small
encoder-decoder that pools along columns only ([1, 2] max pooling at each
of its levels: a range image has few rows and many columns) and upsamples
back with skip connections. The heads, at full resolution, give logits:

- ``class_logits`` (B, C, H, W): one sigmoid score per training class 1..C
  (background is all scores low);
- ``top_logits`` / ``left_logits`` (B, H, W): the pixel above / to the left
  belongs to the same object;
- ``box`` (B, 8, H, W): the box relative to the pixel, encoded as
  dx, dy, dz (m), log length, log width, log height, cos and sin of
  dheading (:func:`decode_box` gives the 7-D ``box_relative``).

3 x 3 convolutions pad columns by wrapping on a full sweep, with zeros on a
crop, and rows with zeros.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from ..rcd import AngularResolution
from .rcd_block import RCDBlock

BOX_CODE_SIZE = 8
FOCAL_PRIOR_LOGIT = -4.6
"""Initial bias of the score heads: probability 0.01 (Lin et al., focal loss)."""


@dataclass(frozen=True)
class RPNConfig:
    """Everything that shapes an :class:`RCDRPN` (stored in its checkpoints)."""

    in_channels: int
    num_classes: int
    horizontal_resolution: float
    vertical_resolution: float
    wrap_columns: bool
    rcd_widths: tuple[float, ...] = (1.0, 3.0)
    """Initial lambda (m) of each input RCD block."""
    rcd_channels: int = 8
    kernel_size: int = 3
    widths: tuple[int, ...] = (16, 24, 32, 48, 64)
    """Channels at full, 1/2, 1/4, ... column resolution (one encoder-decoder level each)."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "RPNConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def image_norm(channels: int) -> nn.GroupNorm:
    """Each channel normalised by its mean and variance over the one image (a GroupNorm of one channel per
    group), then scaled and shifted by learnt per-channel weights.

    That is what BatchNorm computes in training on one frame per step, but
    here scoring computes it too. BatchNorm scores with running averages over
    the last steps' frames, which fit no one frame, and that lost what
    training had learnt (memorisation run with BatchNorm, seed 1: BEV AP 0.565,
    Car 0.694, with the running averages; 0.833, Car 1.0, with each frame's own
    statistics; seed 0: 0.988 against 1.0).
    """
    return nn.GroupNorm(channels, channels)


class RangeConv(nn.Module):
    """3 x 3 convolution + per-image norm (:func:`image_norm`) + ELU; columns padded by wrapping on a full sweep,
    else zeros; rows with zeros.

    ``row_dilation`` spreads the taps over more rows (the image has few),
    widening the vertical context at no extra cost.
    """

    def __init__(self, in_channels: int, out_channels: int, wrap_columns: bool, row_dilation: int = 1):
        super().__init__()
        self.wrap_columns = wrap_columns
        self.row_dilation = row_dilation
        self.conv = nn.Conv2d(in_channels, out_channels, 3, dilation=(row_dilation, 1), bias=False)
        self.norm = image_norm(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = nn.functional.pad(x, (1, 1, 0, 0), mode="circular" if self.wrap_columns else "constant")
        x = nn.functional.pad(x, (0, 0, self.row_dilation, self.row_dilation))
        return nn.functional.elu(self.norm(self.conv(x)))


def _upsample_columns(x: torch.Tensor, width: int) -> torch.Tensor:
    return nn.functional.interpolate(x, size=(x.shape[2], width), mode="nearest")


class RCDRPN(nn.Module):
    """The first stage of the seed paper's detector, small enough to train on a CPU.

    Level k of the encoder-decoder works at 1 / 2^k of the columns with
    ``config.widths[k]`` channels (two 3 x 3 convolutions below the top
    level, the second with row dilation 2); the decoder upsamples each level
    back (nearest, columns only) onto its skip connection.
    """

    def __init__(self, config: RPNConfig):
        super().__init__()
        self.config = config
        resolution = AngularResolution(config.horizontal_resolution, config.vertical_resolution)
        self.rcd = nn.ModuleList(
            RCDBlock(config.in_channels, config.rcd_channels, resolution, config.wrap_columns,
                     kernel_size=config.kernel_size, nominal_width=width)
            for width in config.rcd_widths
        )
        wrap = config.wrap_columns
        widths = config.widths
        stem_in = config.in_channels + config.rcd_channels * len(config.rcd_widths)
        self.encoder = nn.ModuleList([RangeConv(stem_in, widths[0], wrap)])
        for below, width in zip(widths[:-1], widths[1:]):
            self.encoder.append(nn.Sequential(RangeConv(below, width, wrap), RangeConv(width, width, wrap, row_dilation=2)))
        self.decoder = nn.ModuleList(RangeConv(deep + skip, skip, wrap) for skip, deep in zip(widths[:-1], widths[1:]))
        self.class_head = nn.Conv2d(widths[0], config.num_classes, 1)
        self.same_head = nn.Conv2d(widths[0], 2, 1)
        self.box_head = nn.Conv2d(widths[0], BOX_CODE_SIZE, 1)
        # sigmoid(-4.6) = 0.01, the focal-loss paper's start: most pixels are background, and so are most
        # same-object targets (0 on every background pixel), so at 0.5 their loss would swamp the rest.
        for head in (self.class_head, self.same_head):
            nn.init.constant_(head.bias, FOCAL_PRIOR_LOGIT)

    def forward(self, features: torch.Tensor, range_m: torch.Tensor) -> dict[str, torch.Tensor]:
        x = torch.cat([features, *(block(features, range_m) for block in self.rcd)], dim=1)
        levels = [self.encoder[0](x)]
        for stage in self.encoder[1:]:
            levels.append(stage(nn.functional.max_pool2d(levels[-1], (1, 2), ceil_mode=True)))
        y = levels[-1]
        for k in range(len(levels) - 2, -1, -1):
            y = self.decoder[k](torch.cat([_upsample_columns(y, levels[k].shape[3]), levels[k]], dim=1))
        same = self.same_head(y)
        return {
            "class_logits": self.class_head(y),
            "top_logits": same[:, 0],
            "left_logits": same[:, 1],
            "box": self.box_head(y),
        }


def decode_box(code: torch.Tensor) -> torch.Tensor:
    """(B, 7, H, W) ``box_relative`` (dx, dy, dz, l, w, h, dheading) from the (B, 8, H, W) box code."""
    size = torch.exp(code[:, 3:6].clamp(max=5.0))
    heading = torch.atan2(code[:, 7], code[:, 6])
    return torch.cat([code[:, :3], size, heading.unsqueeze(1)], dim=1)


def encode_box(box_relative: torch.Tensor) -> torch.Tensor:
    """(B, 8, H, W) box code of (B, 7, H, W) ``box_relative`` (sizes must be positive where it is used)."""
    size = torch.log(box_relative[:, 3:6].clamp(min=1e-3))
    heading = box_relative[:, 6:7]
    return torch.cat([box_relative[:, :3], size, torch.cos(heading), torch.sin(heading)], dim=1)
