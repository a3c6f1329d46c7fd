"""Run folders (RunLogger) and checkpoints (save/load/latest, RNG states)."""

import json
import random

import numpy as np
import pytest
import torch

from drp_models.runtime.checkpoint import (
    capture_rng_state,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from drp_models.runtime.run_folder import RunLogger, read_metrics


def test_run_logger_writes_config_metrics_and_tensorboard(tmp_path):
    run = tmp_path / "run"
    with RunLogger(run, config={"lr": 3e-4, "preset": "small"}) as logger:
        logger.log(1, {"loss": 1.5, "kl": torch.tensor(0.25)})
        logger.log(2, {"loss": np.float32(1.0)})
    assert json.loads((run / "config.json").read_text()) == {"lr": 3e-4, "preset": "small"}
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2
    first = json.loads(lines[0])
    assert first["step"] == 1 and first["loss"] == 1.5 and first["kl"] == 0.25
    assert isinstance(first["time"], float)
    assert [e["step"] for e in read_metrics(run)] == [1, 2]
    events = list(run.glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


def test_run_logger_resume_drops_steps_after_checkpoint(tmp_path):
    with RunLogger(tmp_path) as logger:
        for step in range(1, 6):
            logger.log(step, {"loss": float(step)})
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 6, "lo')  # torn line of a killed process
    with RunLogger(tmp_path, resume_step=3) as logger:
        logger.log(4, {"loss": 0.0})
    assert [e["step"] for e in read_metrics(tmp_path)] == [1, 2, 3, 4]


def test_run_logger_non_zero_rank_writes_nothing(tmp_path):
    run = tmp_path / "rank1"
    with RunLogger(run, config={"a": 1}, rank=1) as logger:
        logger.log(1, {"loss": 1.0})
    assert not run.exists()


def test_run_logger_rejects_non_numbers_and_writes_video(tmp_path):
    with RunLogger(tmp_path) as logger:
        with pytest.raises(ValueError, match="'name' must be a number"):
            logger.log(1, {"name": "abc"})
        frames = np.random.default_rng(0).integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)
        out = logger.log_video(1, "eval/video", frames, fps=10)
        with pytest.raises(ValueError, match=r"uint8 frames \[T, H, W, 3\]"):
            logger.log_video(1, "bad", frames[..., 0])
    assert out.exists() and out.stat().st_size > 0


def test_checkpoint_round_trip_and_latest(tmp_path):
    assert latest_checkpoint(tmp_path) is None
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    for step in (10, 200, 30):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step, "model": model.state_dict(),
                                                          "optimizer": opt.state_dict()})
    (tmp_path / "checkpoints" / ".step-000000999.pt.tmp-1").write_bytes(b"torn")
    latest = latest_checkpoint(tmp_path)
    assert latest == checkpoint_path(tmp_path, 200)
    state = load_checkpoint(latest)
    assert state["step"] == 200
    restored = torch.nn.Linear(3, 2)
    restored.load_state_dict(state["model"])
    for a, b in zip(model.parameters(), restored.parameters(), strict=True):
        assert torch.equal(a, b)
    opt2 = torch.optim.Adam(restored.parameters(), lr=1e-3)
    opt2.load_state_dict(state["optimizer"])
    assert opt2.state_dict()["state"][0]["step"] == 1
    assert [p.name for p in prune_checkpoints(tmp_path, keep=1)] == [
        "step-000000010.pt", "step-000000030.pt"]
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="must be a dict"):
        save_checkpoint(tmp_path / "x.pt", [1, 2])  # type: ignore[arg-type]


def test_rng_state_round_trip_through_a_checkpoint(tmp_path):
    torch.manual_seed(1)
    np.random.seed(1)
    random.seed(1)
    save_checkpoint(tmp_path / "rng.pt", {"rng": capture_rng_state()})
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    restore_rng_state(load_checkpoint(tmp_path / "rng.pt")["rng"])
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], got[0])
    assert np.array_equal(expected[1], got[1])
    assert expected[2] == got[2]


def test_load_verifies_the_file_and_newest_good_falls_back(tmp_path):
    import warnings

    from drp_models.runtime.atomic_write import CorruptFileError
    from drp_models.runtime.checkpoint import CheckpointFallbackWarning, load_newest_good

    for step in (1, 2, 3):
        save_checkpoint(checkpoint_path(tmp_path, step), {"step": step, "w": torch.ones(50)})
    newest = checkpoint_path(tmp_path, 3)
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit: torch.load alone would not notice
    newest.write_bytes(bytes(data))
    with pytest.raises(CorruptFileError, match="fails its CRC check"):
        load_checkpoint(newest)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        state, path = load_newest_good(tmp_path, load_checkpoint, set_aside_bad=False)
    assert state["step"] == 2 and newest.exists()  # skipped, left in place
    assert [w.category for w in caught] == [CheckpointFallbackWarning]
    with pytest.warns(CheckpointFallbackWarning, match="moved aside"):
        state, path = load_newest_good(tmp_path, load_checkpoint)
    assert path == checkpoint_path(tmp_path, 2) and not newest.exists()
    assert newest.with_name(newest.name + ".corrupt").is_file()
    assert latest_checkpoint(tmp_path) == path
    assert load_newest_good(tmp_path / "empty", load_checkpoint) is None
