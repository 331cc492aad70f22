"""Bilinear sampling of a range-image feature map at fractional pixel positions.

Positions are in index space: pixel (row i, column j) has its centre at
(i, j) (``rangekit.rcd``'s pixel-centre coordinates minus 0.5). Rows are
clamped at the top and bottom edges (a tap above the first laser reads the
first laser); columns are either wrapped around the 360 degree sweep (a full
image: column W is column 0) or clamped (a crop, whose edges are not
neighbours). Gradients flow to the values and to the positions.

One ``torch.nn.functional.grid_sample`` call does the work (``border``
padding clamps). To wrap, the column is taken modulo W and the image gets
one more column, a copy of column 0, so a tap between columns W - 1 and W
blends the last column with the first.
"""
from __future__ import annotations

import torch
from torch.nn import functional


def sample_bilinear(values: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, wrap_columns: bool) -> torch.Tensor:
    """(B, C, N, H, W): ``values`` (B, C, H, W) read at ``rows``, ``cols`` (B, N, H, W) index-space positions."""
    batch, channels, height, width = values.shape
    taps = rows.shape[1]
    if wrap_columns:
        values = torch.cat([values, values[..., :1]], dim=3)
        cols = torch.remainder(cols, width)
    span_x = max(values.shape[3] - 1, 1)
    span_y = max(height - 1, 1)
    grid = torch.stack([cols / span_x * 2 - 1, rows / span_y * 2 - 1], dim=-1)  # align_corners=True: -1, 1 = first, last centre
    grid = grid.reshape(batch, taps * rows.shape[2], rows.shape[3], 2)
    out = functional.grid_sample(values, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(batch, channels, taps, rows.shape[2], rows.shape[3])
