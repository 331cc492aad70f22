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


# --- the RPN and its losses ------------------------------------------------------------------------------------

from rangekit.torch.losses import focal_loss_sum, rpn_losses  # noqa: E402
from rangekit.torch.rpn import RCDRPN, RangeConv, RPNConfig, decode_box, encode_box  # noqa: E402


def test_focal_loss_values():
    logits = torch.tensor([0.0, 0.0, math.log(3.0)], dtype=torch.float64)
    target = torch.tensor([1, 0, 1])
    keep = torch.tensor([True, True, True])
    # p = 0.5: (1 - 0.5)^2 * ln 2 each; p = 0.75 on a positive: 0.25^2 * ln(4/3)
    expected = 2 * 0.25 * math.log(2.0) + 0.0625 * math.log(4.0 / 3.0)
    assert focal_loss_sum(logits, target, keep).item() == pytest.approx(expected, rel=1e-12)
    assert focal_loss_sum(logits, target, torch.tensor([False, True, False])).item() == pytest.approx(0.25 * math.log(2.0))


def _hand_targets(height=2, width=6):
    """One image: box 0 (class 1) on 4 pixels, box 1 (class 2) on 1 pixel, an ignored pixel, an empty pixel."""
    cls = torch.zeros(1, height, width, dtype=torch.int8)
    cls[0, 0, 0:4] = 1
    cls[0, 1, 5] = 2
    cls[0, 1, 0] = -1
    mask = torch.ones(1, height, width, dtype=torch.bool)
    mask[0, 1, 3] = False
    n_points = torch.zeros(1, height, width, dtype=torch.int32)
    n_points[0, 0, 0:4] = 4
    n_points[0, 1, 5] = 1
    box = torch.zeros(1, 7, height, width)
    box[0, 3:6] = 1.0
    box[0, :, 0, 0:4] = torch.tensor([1.0, 0.5, 0.0, 4.0, 1.8, 1.5, 0.2]).view(7, 1)
    box[0, :, 1, 5] = torch.tensor([0.3, 0.0, 0.1, 0.8, 0.6, 1.7, -1.0])
    same = torch.full((1, height, width), -1, dtype=torch.int8)
    same[0, 0, 1:4] = 1
    same[0, 0, 4] = 0
    return {"target/class": cls, "mask": mask, "target/n_points": n_points, "target/box_relative": box,
            "target/top_same": same.clone(), "target/left_same": same, "target/num_valid": torch.tensor([[11]])}


def test_box_loss_counts_each_box_once_whatever_its_pixels():
    batch = _hand_targets()
    code = encode_box(batch["target/box_relative"])
    outputs = {"class_logits": torch.zeros(1, 2, 2, 6), "top_logits": torch.zeros(1, 2, 6),
               "left_logits": torch.zeros(1, 2, 6), "box": code.clone()}
    outputs["box"][0, 0, 0, 0:4] += 2.0  # box 0: every pixel 2 m off in dx (smooth-L1, beta 0.1: 1.95)
    outputs["box"][0, 2, 1, 5] += 1.0  # box 1: 1 m off in dz (0.95)
    outputs["box"][0, 0, 1, 2] += 5.0  # background pixel: no box loss
    losses = rpn_losses(outputs, batch)
    assert losses["box"].item() == pytest.approx((1.95 + 0.95) / 2, rel=1e-6)


def test_score_losses_are_normalised_by_valid_pixels_and_skip_ignored():
    batch = _hand_targets()
    outputs = {"class_logits": torch.zeros(1, 2, 2, 6), "top_logits": torch.zeros(1, 2, 6),
               "left_logits": torch.zeros(1, 2, 6), "box": encode_box(batch["target/box_relative"])}
    per_term = 0.25 * math.log(2.0)  # focal loss of p = 0.5 on either target
    losses = rpn_losses(outputs, batch)
    # class: 2 classes x (12 pixels - 1 empty - 1 ignored) terms; same-object: the 4 pixels with a 0 / 1 target
    assert losses["class"].item() == pytest.approx(2 * 10 * per_term / 11, rel=1e-6)
    assert losses["top"].item() == pytest.approx(4 * per_term / 11, rel=1e-6)
    assert losses["box"].item() == pytest.approx(0.0, abs=1e-12)
    batch["target/num_valid"] = torch.tensor([[22]])
    assert rpn_losses(outputs, batch)["class"].item() == pytest.approx(losses["class"].item() / 2, rel=1e-6)


def test_box_code_round_trip():
    box = torch.tensor([1.5, -0.5, 0.3, 4.2, 1.7, 1.5, -3.0], dtype=torch.float64).view(1, 7, 1, 1)
    assert torch.allclose(decode_box(encode_box(box)), box, atol=1e-12)


def _tiny_rpn(wrap: bool, width=64) -> RCDRPN:
    torch.manual_seed(0)
    config = RPNConfig(5, 3, 2 * math.pi / width, 0.01, wrap, rcd_widths=(1.0,), rcd_channels=4, widths=(4, 4, 4))
    return RCDRPN(config).eval()


@pytest.mark.parametrize("wrap", [True, False])
def test_rpn_shapes_and_seam(wrap):
    """Convolutions, pooling and upsampling reach across the seam only on a full sweep.

    The per-image norms are set aside: they spread every pixel's value over the
    whole image on purpose (an image's statistics), on a crop too.
    """
    model = _tiny_rpn(wrap)
    for module in model.modules():
        if isinstance(module, RangeConv):
            module.norm = torch.nn.Identity()
    features = torch.zeros(1, 5, 4, 64)  # wider than the receptive field (about 40 columns)
    range_m = torch.full((1, 4, 64), 1000.0)  # far: RCD taps stay within a column
    with torch.no_grad():
        base = model(features, range_m)
        features[0, :, 2, 0] = 1.0
        moved = model(features, range_m)
    assert base["class_logits"].shape == (1, 3, 4, 64) and base["box"].shape == (1, 8, 4, 64)
    assert base["top_logits"].shape == base["left_logits"].shape == (1, 4, 64)
    reach = (moved["class_logits"] - base["class_logits"]).abs().amax(dim=(0, 1, 2))
    assert (reach[-1] > 0) == wrap  # the last column sees column 0 only on a full sweep


# --- training, decoding and scoring end to end -----------------------------------------------------------------

import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

from rangekit.errors import ConfigError  # noqa: E402
from rangekit.shards import ShardDataset  # noqa: E402
from rangekit.torch.train import TrainConfig, build_model, evaluate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _convert_fixtures(out: Path, fov: str) -> Path:
    subprocess.run([sys.executable, "-m", "rangekit.cli.main", "convert", "kitti", str(REPO / "fixtures/kitti"),
                    "--out", str(out), "--fov", fov, "--intrinsics", str(REPO / "fixtures/kitti/intrinsics_true.json"),
                    "--workers", "1"], check=True, capture_output=True, cwd=REPO)
    return out


@pytest.fixture(scope="module")
def fixture_shards(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("rcd_shards")
    return {fov: _convert_fixtures(root / fov, fov) for fov in ("front30", "full")}


@pytest.mark.parametrize("fov", ["front30", "full"])
def test_ground_truth_outputs_score_one_end_to_end(fixture_shards, fov):
    """Targets -> decode -> metrics agree: the targets as outputs give every moderate box back, AP 1."""
    from rangekit.decode import target_outputs
    from rangekit.torch.train import score_outputs

    dataset = ShardDataset(fixture_shards[fov])
    result = score_outputs(dataset, lambda item: target_outputs(item, 3))
    assert sorted(result["per_class"]) == ["Car", "Cyclist", "Pedestrian"]
    if fov == "full":
        assert result["bev_ap"] == 1.0
        # the devkit's R40 samples one threshold per 1/40 of recall reached: 15 moderate cars give 15 / 40
        assert result["devkit_per_class"] == {"Car": 15 / 40, "Pedestrian": 0.0, "Cyclist": 0.0}
    else:  # boxes with no pixel in the crop cannot be found: the one moderate pedestrian, 4 of 16 cars
        assert result["per_class"]["Cyclist"] == 1.0 and result["per_class"]["Pedestrian"] == 0.0
        assert result["per_class"]["Car"] == pytest.approx(30 / 40)


def test_scoring_frames_of_another_geometry_is_a_config_error(fixture_shards):
    crop_model = build_model(ShardDataset(fixture_shards["front30"]), TrainConfig(widths=(4, 4), rcd_channels=2))
    with pytest.raises(ConfigError, match="full 360 degree sweeps but the model was trained on crops"):
        evaluate(crop_model, ShardDataset(fixture_shards["full"]))


def test_train_rcd_reports_a_missing_shard_folder_in_one_line(tmp_path):
    result = subprocess.run([sys.executable, str(REPO / "examples/train_rcd.py"), "--shards", str(tmp_path / "none"),
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 1
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "no such file or folder" in result.stderr and str(tmp_path / "none") in result.stderr


MEMORISE_CAR_AP = 0.3
"""Reached: 0.381 (seed 0; 0.446 with BatchNorm, 0.35 before fragments merged at BEV IoU 0.1); 0.75 is the most the
crop allows (4 of 16 moderate cars have no pixel in it)."""
MEMORISE = TrainConfig(epochs=300, workers=0, threads=1, widths=(8, 12, 16, 24), rcd_channels=4, learning_rate=5e-3)
"""The CI memorisation run: the two fixture frames' front 30 degrees, a narrow network, one thread (about 45 s of CPU)."""


def test_memorises_the_fixture_frames(fixture_shards, tmp_path):
    from rangekit.torch.train import train

    dataset = ShardDataset(fixture_shards["front30"])
    untrained = evaluate(build_model(dataset, MEMORISE), dataset)
    model, history = train(dataset, MEMORISE, out=tmp_path, log=lambda line: None)
    trained = evaluate(model, dataset)
    assert (tmp_path / "last.pt").exists()
    assert history[-1]["total"] < 0.2 * history[0]["total"]
    assert untrained["bev_ap"] == 0.0
    assert trained["per_class"]["Car"] >= MEMORISE_CAR_AP, trained


GENERALISE = TrainConfig(epochs=60, workers=0, threads=1, widths=(8, 12, 16, 24), rcd_channels=4, learning_rate=5e-3)
"""The CI generalisation run: 16 simulator frames' front 30 degrees, the narrow network (about 80 s of CPU)."""
GENERALISE_CAR_AP = 0.03
"""Reached: 0.064 (seed 0) on the 16 held-out frames, which an untrained network scores 0 on. (Four held-out frames,
9 moderate cars, were too few to tell networks apart: there the BatchNorm network scored 0.176 and 0.24 with seeds
0 and 1 against this one's 0.057 and 0.02; on these 16 frames it scores 0.042 against 0.064.)"""


def test_beats_an_untrained_network_on_held_out_simulator_frames(tmp_path):
    """Trained on 16 simulator scenes (seeds 10-25), scored on 16 others (1000-1015) that it never saw."""
    from rangekit.torch.experiments import synthetic_shards
    from rangekit.torch.train import train

    training = ShardDataset(synthetic_shards(tmp_path / "train", range(10, 26), fov="front30"))
    heldout = ShardDataset(synthetic_shards(tmp_path / "heldout", range(1000, 1016), fov="front30"))
    untrained = evaluate(build_model(training, GENERALISE), heldout)
    model, _ = train(training, GENERALISE, log=lambda line: None)
    trained = evaluate(model, heldout)
    assert untrained["bev_ap"] == 0.0
    assert trained["per_class"]["Car"] >= GENERALISE_CAR_AP, trained
