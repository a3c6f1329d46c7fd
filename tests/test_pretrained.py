"""save_pretrained / load_pretrained: exact round trip, components, mismatch and name errors."""

import json
import os
import shutil

import pytest
import torch

from drp_models.config import DAEConfig, ImageConfig, ModelConfig, RSSMConfig, get_preset
from drp_models.dae import DualAttentionEncoder
from drp_models.latent_dynamics import LatentDynamicsModel
from drp_models.model import DRPModel
from drp_models.pretrained import (
    PretrainedMismatchError,
    load_pretrained,
    save_pretrained,
    shipped_names,
)

K, P, B, T = 4, 8, 2, 6


def tiny_config(dim: int = 32) -> ModelConfig:
    """A model small enough for fast tests (the small preset shrunk further)."""
    return ModelConfig(
        dae=DAEConfig(num_points=K, patch_size=P, dim=dim, depth=1, heads=2, decoder_dim=16,
                      decoder_depth=1, decoder_heads=2),
        rssm=RSSMConfig(deter=32, hidden=32, stoch=4, classes=4),
        image=ImageConfig(cnn_depth=4),
    )


def make_batch(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, T, K, dtype=torch.bool)
    mask[:, 0] = 0.0  # no motion before the first frame
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "pixels": torch.randint(0, 256, (B, T, 64, 64, 3), generator=g, dtype=torch.uint8),
        "atomic_flow": torch.randn(B, T, K, P, P, 2, generator=g),
        "atomic_coords": torch.rand(B, T, K, 2, generator=g),
        "atomic_mask": mask,
        "is_first": is_first,
    }


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    model = DRPModel(tiny_config()).eval()
    folder = save_pretrained(model, tmp_path / "weights", extra={"steps": 7},
                             model_card="# tiny\n")
    return model, folder


def _outputs(model: DRPModel, batch: dict):
    with torch.no_grad():
        a_agg = model.aggregate(batch)
        torch.manual_seed(1)  # the RSSM samples its latents from the global generator
        loss, metrics = model.losses(batch, generator=torch.Generator().manual_seed(2))
    return a_agg, loss, metrics


def test_round_trip_reproduces_outputs_exactly(saved):
    model, folder = saved
    assert sorted(p.name for p in folder.iterdir()) == [
        "config.json", "model.safetensors", "model_card.md"]
    meta = json.loads((folder / "config.json").read_text())
    assert meta["extra"] == {"steps": 7} and meta["model"]["dae"]["dim"] == 32
    loaded = load_pretrained(folder, device="cpu")
    assert isinstance(loaded, DRPModel) and not loaded.training
    batch = make_batch()
    a_ref, loss_ref, m_ref = _outputs(model, batch)
    a_new, loss_new, m_new = _outputs(loaded, batch)
    assert torch.equal(a_ref, a_new)
    assert torch.equal(loss_ref, loss_new)
    assert m_ref == m_new
    # the path of the safetensors file works as well as its folder
    again = load_pretrained(folder / "model.safetensors", device="cpu")
    assert torch.equal(_outputs(again, batch)[0], a_ref)


def test_components_load_alone(saved):
    model, folder = saved
    dae = load_pretrained(folder, component="dae", device="cpu")
    assert isinstance(dae, DualAttentionEncoder)
    batch = make_batch(3)
    with torch.no_grad():
        args = batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"]
        assert torch.equal(dae(*args, tokens=False).mat, model.aggregate(batch))
        torch.testing.assert_close(dae(*args).mat, model.aggregate(batch))
    dynamics = load_pretrained(folder, component="dynamics", device="cpu")
    assert isinstance(dynamics, LatentDynamicsModel)
    for (name, a), (_, b) in zip(dynamics.state_dict().items(),
                                 model.dynamics.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="component must be one of"):
        load_pretrained(folder, component="decoder")


def test_weights_of_another_config_name_what_differs(saved, tmp_path):
    _, folder = saved
    other = save_pretrained(DRPModel(tiny_config(dim=16)), tmp_path / "other")
    shutil.copy(other / "model.safetensors", folder / "model.safetensors")
    with pytest.raises(PretrainedMismatchError) as info:
        load_pretrained(folder, device="cpu")
    message = str(info.value)
    assert "dae.dim: 32 != 16" in message  # config.json vs the config stored with the weights
    assert "shape mismatches" in message
    assert "mae.encoder.blocks.0.norm_inter.weight: file (16,) vs model (32,)" in message


def test_expected_config_differs_from_a_preset(saved):
    _, folder = saved
    with pytest.raises(PretrainedMismatchError, match=r"dae\.dim: 64 != 32") as info:
        load_pretrained(folder, expected=get_preset("small"), device="cpu")
    assert "rssm.deter: 200 != 32" in str(info.value)


def test_edited_config_lists_missing_and_unexpected_tensors(saved):
    _, folder = saved
    meta = json.loads((folder / "config.json").read_text())
    meta["model"]["dae"]["depth"] = 2
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PretrainedMismatchError, match=r"missing tensors \(\d+\): mae\.encoder"):
        load_pretrained(folder, device="cpu")
    meta["model"]["dae"]["no_such_field"] = 1
    (folder / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PretrainedMismatchError, match="no_such_field"):
        load_pretrained(folder, device="cpu")


def test_unknown_name_lists_shipped_names_and_paths(tmp_path):
    with pytest.raises(ValueError, match=r"shipped names are \[.*\]; a path") as info:
        load_pretrained("drp-no-such-model")
    for name in shipped_names():
        assert name in str(info.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no model.safetensors"):
        load_pretrained(tmp_path / "empty")
    with pytest.raises(ValueError, match="expects a DRPModel"):
        save_pretrained(torch.nn.Linear(2, 2), tmp_path / "x")


def test_shipped_weights_load_by_name_and_run():
    assert "drp-small-sim" in shipped_names()
    model = load_pretrained("drp-small-sim", device="cpu")
    assert model.config == get_preset("small")
    dae = load_pretrained("drp-small-sim", component="dae", device="cpu")
    g = torch.Generator().manual_seed(0)
    b, t, k, p = 1, 4, 16, 16
    batch = {
        "atomic_flow": torch.randn(b, t, k, p, p, 2, generator=g),
        "atomic_coords": torch.rand(b, t, k, 2, generator=g),
        "atomic_mask": torch.ones(b, t, k, dtype=torch.bool),
    }
    with torch.no_grad():
        a_agg = model.aggregate(batch)
        out = dae(batch["atomic_flow"], batch["atomic_coords"], batch["atomic_mask"])
    assert a_agg.shape == (b, t, model.config.dae.dim) and torch.isfinite(a_agg).all()
    torch.testing.assert_close(out.mat, a_agg)


def test_weights_get_the_usual_file_mode(saved):
    _, folder = saved
    umask = os.umask(0)
    os.umask(umask)
    for name in ("model.safetensors", "config.json", "model_card.md"):
        assert (folder / name).stat().st_mode & 0o777 == 0o666 & ~umask, name


@pytest.mark.parametrize("keep", [0.5, 0.0])
def test_truncated_weights_are_one_line_naming_the_file(saved, keep):
    from drp_models.runtime.atomic_write import CorruptFileError

    _, folder = saved
    weights = folder / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(CorruptFileError) as info:
        load_pretrained(folder, device="cpu")
    message = str(info.value)
    assert message.startswith(f"{weights} is unreadable (safetensors file cut short")
    assert len(message.splitlines()) == 1


def test_cli_finetune_with_truncated_weights_is_one_line(saved, tmp_path, capsys):
    from agents.apps.cli import main

    _, folder = saved
    weights = folder / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:5000])
    assert main(["finetune", "--env", "DRP/Reach-v0", "--pretrained", str(folder), "--steps",
                 "1", "--logdir", str(tmp_path / "run")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"{weights} is unreadable" in lines[0]
