"""The range-conditioned dilated (RCD) block of Bewley et al. (CoRL 2020).

For each pixel with range r the block reads its input at N points of a
learnable pattern G (initialised to a uniform k x k grid, offsets in units of
the dilation, ``rangekit.rcd.kernel_offsets``), scaled by
sigma(r, lambda) = arctan(lambda / r) radians and turned into pixels by the
image's angular resolution in each direction (``rangekit.rcd``): a tap with
pattern offset (g_row, g_col) sits g_row * sigma / vertical rows and
g_col * sigma / horizontal columns from the centre, so an object covers the
same pattern at any range. The steps:

1. input PConv: a 1x1 convolution to ``sample_channels`` (C = 3) channels;
2. bilinear sampler at the N taps (rows clamped, columns wrapped on a full
   sweep, :func:`~rangekit.torch.sampler.sample_bilinear`);
3. soft range gating: each tap is weighted by exp(-(r_tap - r)^2 / (2 gamma^2)),
   r_tap the range sampled at the tap, gamma (metres) learnable, initially 1 m,
   so taps that fall on a different surface fade out;
4. final PConv over the N * C gated samples, plus a pass-through PConv of the
   centre pixel's input;
5. LayerNorm over the channels of each pixel, then ELU.

lambda (metres) and gamma are plain learnable scalars; sigma uses
atan2(lambda, r), so an empty pixel (range 0) gets a finite quarter-turn
angle and finite gradients.
"""
from __future__ import annotations

import torch
from torch import nn

from ..rcd import AngularResolution, kernel_offsets
from .sampler import sample_bilinear


def grid_pattern(kernel_size: int) -> torch.Tensor:
    """(k*k, 2) (row, column) offsets of a uniform k x k grid in units of the dilation, row-major."""
    offsets = torch.tensor(kernel_offsets(kernel_size), dtype=torch.float32)
    rows, cols = torch.meshgrid(offsets, offsets, indexing="ij")
    return torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=1)


class PixelLayerNorm(nn.Module):
    """LayerNorm over the channel axis of a (B, C, H, W) map, each pixel on its own."""

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = x.mean(dim=1, keepdim=True)
        var = x.var(dim=1, unbiased=False, keepdim=True)
        scale = self.weight.view(1, -1, 1, 1)
        return (x - mean) / torch.sqrt(var + self.eps) * scale + self.bias.view(1, -1, 1, 1)


class RCDBlock(nn.Module):
    """One RCD block: (B, in_channels, H, W) features and (B, H, W) range (m) -> (B, out_channels, H, W).

    ``resolution`` gives radians per column and per row of the images it will
    see; ``wrap_columns`` says they span the full 360 degree sweep (a crop:
    False, its columns are clamped). ``nominal_width`` is lambda's initial
    value (m), ``gate_width`` gamma's (m).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        resolution: AngularResolution,
        wrap_columns: bool = True,
        kernel_size: int = 3,
        sample_channels: int = 3,
        nominal_width: float = 1.0,
        gate_width: float = 1.0,
    ):
        super().__init__()
        self.resolution = resolution
        self.wrap_columns = wrap_columns
        self.sample_channels = sample_channels
        self.pattern = nn.Parameter(grid_pattern(kernel_size))
        self.nominal_width = nn.Parameter(torch.tensor(float(nominal_width)))
        self.gate_width = nn.Parameter(torch.tensor(float(gate_width)))
        self.input_pconv = nn.Conv2d(in_channels, sample_channels, 1)
        self.pass_pconv = nn.Conv2d(in_channels, out_channels, 1)
        self.final_pconv = nn.Conv2d(sample_channels * len(self.pattern), out_channels, 1)
        self.norm = PixelLayerNorm(out_channels)

    @property
    def taps(self) -> int:
        return len(self.pattern)

    def tap_positions(self, range_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, cols) (B, N, H, W): index-space positions of every pixel's taps."""
        batch, height, width = range_m.shape
        sigma = torch.atan2(self.nominal_width.to(range_m.dtype), range_m).unsqueeze(1)
        pattern = self.pattern.to(range_m.dtype)
        row_offset = pattern[:, 0].view(1, -1, 1, 1) * sigma / self.resolution.vertical
        col_offset = pattern[:, 1].view(1, -1, 1, 1) * sigma / self.resolution.horizontal
        rows = torch.arange(height, dtype=range_m.dtype, device=range_m.device).view(1, 1, -1, 1)
        cols = torch.arange(width, dtype=range_m.dtype, device=range_m.device).view(1, 1, 1, -1)
        return rows + row_offset, cols + col_offset

    def gated_samples(self, features: torch.Tensor, range_m: torch.Tensor) -> torch.Tensor:
        """(B, C, N, H, W): the input PConv's output at every tap, times its range gate."""
        rows, cols = self.tap_positions(range_m)
        reduced = self.input_pconv(features)
        stacked = torch.cat([reduced, range_m.unsqueeze(1)], dim=1)
        sampled = sample_bilinear(stacked, rows, cols, self.wrap_columns)
        tap_range = sampled[:, -1]
        gate = torch.exp(-0.5 * ((tap_range - range_m.unsqueeze(1)) / self.gate_width) ** 2)
        return sampled[:, :-1] * gate.unsqueeze(1)

    def pre_activation(self, features: torch.Tensor, range_m: torch.Tensor) -> torch.Tensor:
        """(B, out_channels, H, W): final PConv of the gated samples plus the pass-through PConv, before norm."""
        samples = self.gated_samples(features, range_m)
        batch, channels, taps, height, width = samples.shape
        return self.final_pconv(samples.reshape(batch, channels * taps, height, width)) + self.pass_pconv(features)

    def forward(self, features: torch.Tensor, range_m: torch.Tensor) -> torch.Tensor:
        return nn.functional.elu(self.norm(self.pre_activation(features, range_m)))
