"""The reference RCD model (rangekit.torch): the block against first principles, the RPN, its losses, training.

Skipped cleanly where torch is not installed; the core's independence from
torch is tested in tests/test_torch_free.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rangekit.rcd import AngularResolution  # noqa: E402
from rangekit.torch import RCDBlock, sample_bilinear  # noqa: E402


def _block(in_channels=2, out_channels=3, resolution=AngularResolution(0.05, 0.08), wrap=True, kernel_size=3,
           seed=0, dtype=torch.float64, **kwargs) -> RCDBlock:
    torch.manual_seed(seed)
    block = RCDBlock(in_channels, out_channels, resolution, wrap_columns=wrap, kernel_size=kernel_size, **kwargs)
    with torch.no_grad():  # break the grid's symmetry so every tap position is tested
        block.pattern.add_(0.3 * torch.rand_like(block.pattern) - 0.15)
    return block.to(dtype)


def _brute_force_pre_activation(block: RCDBlock, features: torch.Tensor, range_m: torch.Tensor) -> torch.Tensor:
    """The block's pre-norm output, one pixel, tap and corner at a time, from the paper's definition."""
    batch, _, height, width = features.shape
    lam, gamma = block.nominal_width, block.gate_width
    reduced = block.input_pconv(features)
    outputs = []
    for b in range(batch):
        rows_out = []
        for i in range(height):
            cols_out = []
            for j in range(width):
                r = range_m[b, i, j]
                sigma = torch.atan(lam / r)
                samples = []
                for c in range(block.sample_channels):
                    for n in range(block.taps):
                        v = i + block.pattern[n, 0] * sigma / block.resolution.vertical
                        u = j + block.pattern[n, 1] * sigma / block.resolution.horizontal
                        v0, u0 = math.floor(float(v.detach())), math.floor(float(u.detach()))
                        fv, fu = v - v0, u - u0
                        value = features.new_zeros(())
                        tap_range = features.new_zeros(())
                        for dv, wv in ((0, 1 - fv), (1, fv)):
                            for du, wu in ((0, 1 - fu), (1, fu)):
                                row = min(max(v0 + dv, 0), height - 1)
                                col = (u0 + du) % width if block.wrap_columns else min(max(u0 + du, 0), width - 1)
                                value = value + wv * wu * reduced[b, c, row, col]
                                tap_range = tap_range + wv * wu * range_m[b, row, col]
                        gate = torch.exp(-((tap_range - r) ** 2) / (2 * gamma**2))
                        samples.append(value * gate)
                stacked = torch.stack(samples)
                final = block.final_pconv.weight[:, :, 0, 0] @ stacked + block.final_pconv.bias
                passed = block.pass_pconv.weight[:, :, 0, 0] @ features[b, :, i, j] + block.pass_pconv.bias
                cols_out.append(final + passed)
            rows_out.append(torch.stack(cols_out, dim=-1))
        outputs.append(torch.stack(rows_out, dim=-2))
    return torch.stack(outputs)


def _small_inputs(seed=1, shape=(2, 2, 4, 6)):
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(*shape, generator=gen, dtype=torch.float64)
    range_m = 2.0 + 3.0 * torch.rand(shape[0], *shape[2:], generator=gen, dtype=torch.float64)
    return features, range_m


@pytest.mark.parametrize("wrap", [True, False])
def test_block_matches_brute_force_values_and_gradients(wrap):
    block = _block(wrap=wrap)
    features, range_m = _small_inputs()
    features.requires_grad_(True)
    fast = block.pre_activation(features, range_m)
    slow = _brute_force_pre_activation(block, features, range_m)
    assert fast.shape == slow.shape == (2, 3, 4, 6)
    assert torch.allclose(fast, slow, atol=1e-12, rtol=0)
    weights = torch.randn_like(fast)
    params = [features, block.nominal_width, block.pattern, block.gate_width, block.input_pconv.weight,
              block.final_pconv.weight, block.pass_pconv.weight]
    fast_grads = torch.autograd.grad((fast * weights).sum(), params)
    slow_grads = torch.autograd.grad((slow * weights).sum(), params)
    for name, a, b in zip(["features", "lambda", "G", "gamma", "input", "final", "pass"], fast_grads, slow_grads):
        assert torch.allclose(a, b, atol=1e-10, rtol=0), name
        assert a.abs().max() > 0, name  # every parameter takes part


def test_block_gradients_match_finite_differences():
    """torch.autograd.gradcheck in float64 over the input, lambda, G, gamma and the final PConv's weights."""
    block = _block(in_channels=2, out_channels=2)
    features, range_m = _small_inputs(seed=2, shape=(1, 2, 3, 5))
    names = ("nominal_width", "pattern", "gate_width", "final_pconv.weight")

    def run(x, *values):
        return torch.func.functional_call(block, dict(zip(names, values)), (x, range_m))

    params = dict(block.named_parameters())
    inputs = (features.clone().requires_grad_(True), *(params[n].detach().clone().requires_grad_(True) for n in names))
    assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6)


def _integer_dilation_setup(dilation: int, range_m: float = 10.0, lam: float = 1.5):
    sigma = math.atan(lam / range_m)
    resolution = AngularResolution(horizontal=sigma / dilation, vertical=sigma / dilation)
    return resolution, lam


@pytest.mark.parametrize("dilation", [1, 2])
def test_constant_range_integer_dilation_is_a_dilated_convolution(dilation):
    resolution, lam = _integer_dilation_setup(dilation)
    torch.manual_seed(3)
    block = RCDBlock(2, 4, resolution, wrap_columns=True, kernel_size=3, nominal_width=lam).double()
    features = torch.randn(1, 2, 7, 9, dtype=torch.float64)
    range_m = torch.full((1, 7, 9), 10.0, dtype=torch.float64)
    reduced = block.input_pconv(features)
    # rows: replicate (clamped) padding; columns: circular (the 360 degree sweep)
    padded = torch.nn.functional.pad(reduced, (dilation, dilation, 0, 0), mode="circular")
    padded = torch.nn.functional.pad(padded, (0, 0, dilation, dilation), mode="replicate")
    kernel = block.final_pconv.weight.reshape(4, block.sample_channels, 3, 3)
    expected = torch.nn.functional.conv2d(padded, kernel, block.final_pconv.bias, dilation=dilation)
    expected = expected + block.pass_pconv(features)
    got = block.pre_activation(features, range_m)
    assert torch.allclose(got, expected, atol=1e-9, rtol=0)
    full = torch.nn.functional.elu(block.norm(expected))
    assert torch.allclose(block(features, range_m), full, atol=1e-9, rtol=0)


def test_seam_wrapping_sees_column_zero_from_the_last_column():
    height, width = 3, 8
    values = torch.zeros(1, 1, height, width, dtype=torch.float64)
    values[0, 0, 1, 0] = 5.0
    rows = torch.full((1, 1, height, width), 1.0, dtype=torch.float64)
    cols = torch.arange(width, dtype=torch.float64).view(1, 1, 1, -1).expand(1, 1, height, width) + 1.0
    wrapped = sample_bilinear(values, rows, cols, wrap_columns=True)
    assert wrapped[0, 0, 0, 1, width - 1] == 5.0  # the tap right of the last column is column 0
    clamped = sample_bilinear(values, rows, cols, wrap_columns=False)
    assert clamped[0, 0, 0, 1, width - 1] == 0.0  # a crop's edges are not neighbours
    # half a column past the seam: half of column W-1 and half of column 0
    half = sample_bilinear(values, rows, cols - 0.5, wrap_columns=True)
    assert half[0, 0, 0, 1, width - 1] == 2.5


def test_seam_wrapping_in_the_block():
    resolution, lam = _integer_dilation_setup(1)
    torch.manual_seed(4)
    block = RCDBlock(1, 2, resolution, wrap_columns=True, kernel_size=3, nominal_width=lam).double()
    features = torch.zeros(1, 1, 3, 8, dtype=torch.float64)
    range_m = torch.full((1, 3, 8), 10.0, dtype=torch.float64)
    base = block.pre_activation(features, range_m)
    features[0, 0, 1, 0] = 1.0
    moved = block.pre_activation(features, range_m) - base
    assert moved[0, :, 1, 7].abs().max() > 1e-3  # column 0 is inside column W-1's receptive field
    assert torch.all(moved[0, :, :, 2:7] == 0)  # not inside columns 2..6's


def test_range_gate_fades_taps_on_another_surface():
    resolution, lam = _integer_dilation_setup(1)
    torch.manual_seed(5)
    block = RCDBlock(2, 2, resolution, wrap_columns=True, kernel_size=3, nominal_width=lam).double()
    features = torch.randn(1, 2, 4, 6, dtype=torch.float64)
    flat = torch.full((1, 4, 6), 10.0, dtype=torch.float64)
    stepped = flat.clone()
    stepped[:, :, 1::2] = 10.0 + 3.0  # every other column 3 m (3 gamma) behind
    plain, gated = block.gated_samples(features, flat), block.gated_samples(features, stepped)
    centre, right = 4, 5  # taps (row 0, column 0) and (row 0, column +1) of the 3 x 3 grid
    even = slice(0, None, 2)
    assert torch.allclose(gated[..., centre, :, even], plain[..., centre, :, even], atol=1e-12)
    assert torch.allclose(gated[..., right, :, even], plain[..., right, :, even] * math.exp(-4.5), atol=1e-12)
