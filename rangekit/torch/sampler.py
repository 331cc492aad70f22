"""Bilinear sampling of a range-image feature map at fractional pixel positions.

Positions are in index space: pixel (row i, column j) has its centre at
(i, j) (``rangekit.rcd``'s pixel-centre coordinates minus 0.5). Rows are
clamped at the top and bottom edges (a tap above the first laser reads the
first laser); columns are either wrapped around the 360 degree sweep (a full
image: column W is column 0) or clamped (a crop, whose edges are not
neighbours). Gradients flow to the values and to the positions.
"""
from __future__ import annotations

import torch


def sample_bilinear(values: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, wrap_columns: bool) -> torch.Tensor:
    """(B, C, N, H, W): ``values`` (B, C, H, W) read at ``rows``, ``cols`` (B, N, H, W) index-space positions."""
    batch, channels, height, width = values.shape
    row0 = torch.floor(rows)
    col0 = torch.floor(cols)
    row_frac = (rows - row0).unsqueeze(1)
    col_frac = (cols - col0).unsqueeze(1)
    row0 = row0.long()
    col0 = col0.long()
    row_pair = (row0.clamp(0, height - 1), (row0 + 1).clamp(0, height - 1))
    if wrap_columns:
        col_pair = (col0.remainder(width), (col0 + 1).remainder(width))
    else:
        col_pair = (col0.clamp(0, width - 1), (col0 + 1).clamp(0, width - 1))
    flat = values.reshape(batch, channels, height * width)

    def read(row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        index = (row * width + col).reshape(batch, 1, -1).expand(batch, channels, -1)
        return torch.gather(flat, 2, index).reshape(batch, channels, *rows.shape[1:])

    top = read(row_pair[0], col_pair[0]) * (1 - col_frac) + read(row_pair[0], col_pair[1]) * col_frac
    bottom = read(row_pair[1], col_pair[0]) * (1 - col_frac) + read(row_pair[1], col_pair[1]) * col_frac
    return top * (1 - row_frac) + bottom * row_frac
