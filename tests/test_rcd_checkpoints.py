"""RCD-RPN checkpoints: written atomically, read back exactly, and bad or foreign files refused by name."""
from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from rangekit.errors import InputError  # noqa: E402
from rangekit.torch.rpn import RCDRPN, RPNConfig  # noqa: E402
from rangekit.torch.train import TrainConfig, load_model, save_checkpoint  # noqa: E402

CONFIG = RPNConfig(5, 3, 2 * math.pi / 256, 0.01, True, rcd_channels=4, widths=(8, 8))


def _saved(tmp_path, config: RPNConfig = CONFIG):
    torch.manual_seed(1)
    model = RCDRPN(config)
    path = tmp_path / "run" / "last.pt"
    save_checkpoint(path, model, torch.optim.Adam(model.parameters()), 3, TrainConfig())
    return model, path


def test_a_checkpoint_reads_back_to_the_same_outputs(tmp_path):
    model, path = _saved(tmp_path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]  # no partial file left beside it
    features, range_m = torch.rand(1, 5, 8, 256), 5.0 + 40.0 * torch.rand(1, 8, 256)
    loaded = load_model(path)
    with torch.no_grad():
        expected, got = model.eval()(features, range_m), loaded.eval()(features, range_m)
    for name in expected:
        assert torch.equal(expected[name], got[name]), name


def test_a_missing_or_damaged_checkpoint_is_an_input_error_naming_it(tmp_path):
    _, path = _saved(tmp_path)
    with pytest.raises(InputError, match=r"nothing\.pt: no such checkpoint"):
        load_model(tmp_path / "nothing.pt")
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match=r"damaged\.pt: not a readable torch checkpoint"):
        load_model(damaged)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(InputError, match=r"other\.pt: not a checkpoint of rangekit\.torch\.train"):
        load_model(other)


def test_weights_of_another_network_are_an_input_error_naming_the_file(tmp_path):
    """A checkpoint whose weights are not this version's layers (say, BatchNorm running statistics) is refused."""
    model, path = _saved(tmp_path)
    state = torch.load(path, weights_only=True)
    state["model"]["encoder.0.norm.running_mean"] = torch.zeros(8)
    torch.save(state, tmp_path / "older.pt")
    with pytest.raises(InputError, match=r"older\.pt: its weights do not fit .*unexpected \['encoder\.0\.norm\.running_mean'\]"):
        load_model(tmp_path / "older.pt")
    state = torch.load(path, weights_only=True)
    state["model_config"]["widths"] = [8, 16]
    torch.save(state, tmp_path / "resized.pt")
    with pytest.raises(InputError, match=r"resized\.pt: its weights do not fit .*size mismatch"):
        load_model(tmp_path / "resized.pt")
    state["model_config"]["colour"] = "red"
    torch.save(state, tmp_path / "unknown.pt")
    with pytest.raises(InputError, match=r"unknown\.pt: its model_config does not describe"):
        load_model(tmp_path / "unknown.pt")
