"""The transfer benchmark (benchmarks/transfer.py, transfer_data.py, probing.py): its fixed data
rebuilt identically from a seed, probes that find what is there and only that, and the
world-model transfer loop on the fine-tuning world model."""

import numpy as np
import pytest
import torch

from benchmarks.probing import choose_alpha, probe, r2_per_column
from benchmarks.transfer import (
    RunSpec,
    evaluate_world_model,
    held_out_batch,
    latent_features,
    probe_scores,
    train_world_model,
    zero_shot_dynamics,
)
from benchmarks.transfer_data import DataSpec, build, load, split, state_names


def test_a_probe_reads_a_linear_map_and_chooses_little_ridge_for_it():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 8))
    y = x @ rng.normal(size=(8, 3))
    groups = np.repeat(np.arange(6), 100)
    r2, alpha = probe(x[:400], y[:400], groups[:400], x[400:], y[400:])
    assert np.all(r2 > 0.999) and alpha <= 1.0
    noise = rng.normal(size=(600, 3))
    r2, alpha = probe(x[:400], noise[:400], groups[:400], x[400:], noise[400:])
    assert np.all(r2 < 0.02) and alpha >= 100.0
    with pytest.raises(ValueError, match="two groups"):
        choose_alpha(x, y, np.zeros(600))


def test_columns_that_do_not_vary_are_not_scored():
    rng = np.random.default_rng(1)
    y = np.stack([rng.normal(size=50), np.full(50, 3.0), 1e-4 * rng.normal(size=50)], 1)
    fit_var = np.array([1.0, 0.0, 1.0])  # column 3 moved in the fitting rows, not here
    r2 = r2_per_column(y, y * 0.5, fit_var)
    assert np.isfinite(r2[0]) and np.isnan(r2[1]) and np.isnan(r2[2])


def test_data_spec_refuses_bad_values():
    with pytest.raises(ValueError, match="registered DRP env"):
        DataSpec("DRP/Nope-v0")
    with pytest.raises(ValueError, match="held-out"):
        DataSpec("DRP/WalkerRun-v0", episodes=4, fit_episodes=4)
    with pytest.raises(ValueError, match="steps"):
        DataSpec("DRP/WalkerRun-v0", steps=1.5)


@pytest.mark.parametrize("env_id", ["DRP/WalkerRun-v0", "DRP/Reach-v0"])
def test_the_fixed_data_is_rebuilt_identically_from_its_seed(env_id, tmp_path):
    spec = DataSpec(env_id, episodes=2, fit_episodes=1, steps=5, seed=3)
    first = load(spec, tmp_path)  # built and cached
    again = build(spec)
    assert set(first) == set(again)
    for key in first:
        assert np.array_equal(first[key], again[key]), key
    cached = load(spec, tmp_path)
    assert all(np.array_equal(first[k], cached[k]) for k in first)
    other = build(DataSpec(env_id, episodes=2, fit_episodes=1, steps=5, seed=4))
    assert not np.array_equal(first["pixels"], other["pixels"])
    names = state_names(env_id)
    assert first["pixels"].shape[:2] == (2, 6)
    assert first["positions"].shape[-1] == len(names["positions"])
    assert first["velocities"].shape[-1] == len(names["velocities"])
    assert np.all(first["action"][:, 0] == 0) and np.any(first["action"][:, 1:] != 0)
    fit, held = split(first, spec)
    assert fit["pixels"].shape[0] == 1 and held["pixels"].shape[0] == 1


def test_a_corrupt_cache_is_rebuilt_with_a_warning(tmp_path):
    spec = DataSpec("DRP/WalkerRun-v0", episodes=2, fit_episodes=1, steps=3)
    good = load(spec, tmp_path)
    (tmp_path / spec.file_name).write_bytes(b"not an npz")
    with pytest.warns(UserWarning, match="unreadable"):
        again = load(spec, tmp_path)
    assert np.array_equal(good["pixels"], again["pixels"])


@pytest.fixture(scope="module")
def walker(tmp_path_factory):
    spec = DataSpec("DRP/WalkerRun-v0", episodes=4, fit_episodes=3, steps=20)
    return spec, load(spec, tmp_path_factory.mktemp("transfer"))


def test_probe_scores_find_the_state_in_the_state_and_little_in_noise(walker):
    spec, data = walker
    state = np.concatenate([data["positions"][:, 1:], data["velocities"][:, 1:]], -1)
    scores = probe_scores(state, data, spec)
    assert scores["positions"] > 0.999 and scores["velocities"] > 0.999
    noise = np.random.default_rng(0).normal(size=state.shape[:2] + (20,))
    assert probe_scores(noise, data, spec)["mean"] < 0.05


def test_latent_features_of_a_drp_model_have_one_row_per_step(walker):
    from drp_models import DRPModel
    from drp_models.config import get_preset

    spec, data = walker
    torch.manual_seed(0)
    model = DRPModel(get_preset("small"))
    feats = latent_features(model, data, chunk=3)
    rssm = model.config.rssm
    assert feats["z"].shape == (4, 20, rssm.deter + rssm.stoch * rssm.classes)
    assert feats["agg"].shape == (4, 20, model.config.dae.dim)
    again = latent_features(model, data, chunk=3)
    assert np.array_equal(feats["z"], again["z"])  # seeded: the same posterior samples
    other = latent_features(model, data, chunk=2)  # a^agg has no sampling: any chunking
    assert np.allclose(feats["agg"], other["agg"], atol=1e-5)


def test_run_specs_parse_label_weights_and_overrides():
    assert RunSpec.parse("drp") == RunSpec("drp", "drp")
    spec = RunSpec.parse("dec=drp@some/folder+decoder_init=pretrained+seq_len=8")
    assert spec == RunSpec("dec", "drp", "some/folder",
                           {"decoder_init": "pretrained", "seq_len": "8"})
    with pytest.raises(ValueError, match="valid variants"):
        RunSpec.parse("dreamer")
    with pytest.raises(ValueError, match="field=value"):
        RunSpec.parse("drp+oops")


def test_world_model_transfer_trains_and_evaluates_on_held_out_episodes(walker, tmp_path):
    spec, data = walker
    folder = tmp_path / "data"
    load(spec, folder)
    result = train_world_model("DRP/WalkerRun-v0", RunSpec("scratch", "scratch"), 0, spec,
                               updates=2, evals=2, preset="tiny", progress=False,
                               data_dir=folder)
    assert [p["update"] for p in result["curve"]] == [0, 1, 2]
    for point in result["curve"]:
        assert all(np.isfinite(point[k]) for k in ("image_nll", "reward_se", "open_loop_1",
                                                   "open_loop_5", "open_loop_15"))


def test_a_finished_world_model_run_is_read_back_not_retrained(walker, tmp_path, monkeypatch):
    import benchmarks.transfer as transfer

    spec, _ = walker
    calls = []

    def fake_train(*args):
        calls.append(args)
        return {"curve": [{"update": 0}], "seed": args[2]}

    monkeypatch.setattr(transfer, "train_world_model", fake_train)
    run = RunSpec("scratch", "scratch")
    first = transfer.cached_world_model(tmp_path, "DRP/WalkerRun-v0", run, 0, spec, 2, 2,
                                        "tiny", False, tmp_path)
    again = transfer.cached_world_model(tmp_path, "DRP/WalkerRun-v0", run, 0, spec, 2, 2,
                                        "tiny", False, tmp_path)
    assert first == again and len(calls) == 1
    transfer.cached_world_model(tmp_path, "DRP/WalkerRun-v0", run, 0, spec, 3, 2, "tiny",
                                False, tmp_path)  # other settings: trained again
    assert len(calls) == 2


def test_held_out_evaluation_is_deterministic_and_sees_the_replays_quantised_flow(walker):
    from agents import Finetuner

    spec, data = walker
    _, held = split(data, spec)
    batch = held_out_batch(held)
    flow = held["atomic_flow"].astype(np.float32)
    assert batch["atomic_flow"].dtype == np.float32
    assert np.abs(batch["atomic_flow"] - flow).max() <= np.abs(flow).max() / 254 + 1e-6
    ft = Finetuner.from_env("DRP/WalkerRun-v0", variant="drp", preset="tiny", seed=0)
    try:
        a = evaluate_world_model(ft.world_model, batch, seed=1)
        b = evaluate_world_model(ft.world_model, batch, seed=1)
    finally:
        ft.close()
    assert a == b


def test_the_positive_control_renders_the_targets_only_when_asked(tmp_path):
    from benchmarks.transfer import control_sources
    from drp_envs.registration import ENV_IDS
    from drp_models.data.sim_videos import render_corpus

    sources = control_sources()
    assert len(sources) == len(ENV_IDS)
    walker = [s for s in sources if s.domain == "walker"]
    with pytest.raises(ValueError, match="evaluation target"):
        render_corpus(tmp_path / "no", 1, 3, sources=walker, progress=False)
    paths = render_corpus(tmp_path / "yes", 1, 3, sources=walker, progress=False,
                          allow_targets=True)
    assert len(paths) == 1 and paths[0].is_file()


def test_zero_shot_dynamics_scores_a_model_on_held_out_episodes(walker):
    from drp_models import DRPModel
    from drp_models.config import get_preset

    spec, data = walker
    _, held = split(data, spec)
    torch.manual_seed(0)
    model = DRPModel(get_preset("small"))
    a = zero_shot_dynamics(model, held)
    assert a == zero_shot_dynamics(model, held)  # seeded
    assert set(a) == {"image_nll", "kl", "open_loop_5"}
    # a random decoder's mean is near 0 (grey): its error is about half the frames' energy
    x = held["pixels"].astype(np.float64) / 255.0 - 0.5
    energy = 0.5 * (x ** 2).sum(axis=(-3, -2, -1)).mean()
    assert 0.3 * energy < a["image_nll"] < 3 * energy and a["kl"] >= 0


def test_the_snapshots_of_a_run_are_probed_in_step_order_and_plotted(tmp_path):
    from benchmarks.transfer import plot_probe_steps, run_probes, snapshot_bundles
    from drp_models import DRPModel
    from drp_models.config import get_preset
    from drp_models.pretrain import snapshot_folder
    from drp_models.pretrained import save_pretrained

    run = tmp_path / "run"
    for step, folder in ((4, run / "pretrained"), (2, snapshot_folder(run, 2))):
        torch.manual_seed(step)
        save_pretrained(DRPModel(get_preset("small")), folder,
                        extra={"steps": step, "taken_at": {"step": step}})
    steps = snapshot_bundles(run)
    assert list(steps.values()) == [2, 4] and list(steps)[1] == str(run / "pretrained")
    with pytest.raises(ValueError, match="holds no pre-trained weights"):
        snapshot_bundles(tmp_path / "empty")
    spec_kw = {"episodes": 4, "fit_episodes": 3, "steps": 20, "seed": 0}
    results = run_probes(["DRP/WalkerRun-v0"], list(steps), [0], spec_kw, progress=False,
                         data_dir=tmp_path / "data", out=tmp_path / "out")
    assert set(results["DRP/WalkerRun-v0"]) == {*steps, *(f"random {m}" for m in steps)}
    # one architecture: its random-init row is computed once and shared by both bundles
    stored = sorted(f.name for f in (tmp_path / "out" / "probe-runs").iterdir())
    assert len(stored) == 3 and sum(name.startswith("WalkerRun-v0-random-") for name in stored) == 1
    rows = results["DRP/WalkerRun-v0"]
    assert rows[f"random {list(steps)[0]}"] == rows[f"random {list(steps)[1]}"]
    assert run_probes(["DRP/WalkerRun-v0"], list(steps), [0], spec_kw, progress=False,
                      data_dir=tmp_path / "data", out=tmp_path / "out") == results
    png = plot_probe_steps(results, steps, tmp_path / "out")
    import cv2

    image = cv2.imread(str(png))
    assert image is not None and len(np.unique(image.reshape(-1, 3), axis=0)) > 10
