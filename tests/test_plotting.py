"""plot_runs: grouping by name without seed or by config, mean/band over seeds, PNG output."""

import numpy as np
import pytest

from agents.apps.plotting import aggregate, find_runs, plot_runs, run_label, strip_seed
from drp_models.runtime.run_folder import RunLogger


def write_run(root, name, variant, seed, offset=0.0, steps=(0, 1000, 2000, 3000)):
    logger = RunLogger(root / name, {"variant": variant, "seed": seed, "env_id": "DRP/Reach-v0"},
                       tensorboard=False)
    for i, step in enumerate(steps):
        logger.log(step, {"train/loss": 1.0 / (i + 1)})
        logger.log(step, {"eval/score": i * 10.0 + offset + seed})
    logger.close()
    return root / name


def test_strip_seed():
    assert strip_seed("drp-reach-seed2") == "drp-reach"
    assert strip_seed("drp_reach_s1") == "drp_reach"
    assert strip_seed("walker-v0") == "walker-v0"


def test_plot_three_seeds_writes_png(tmp_path):
    for seed in range(3):
        write_run(tmp_path / "runs", f"drp-reach-seed{seed}", "drp", seed)
        write_run(tmp_path / "runs", f"scratch-reach-seed{seed}", "scratch", seed, offset=-5)
    runs = find_runs([tmp_path / "runs"])
    assert len(runs) == 6
    assert {run_label(r) for r in runs} == {"drp-reach", "scratch-reach"}
    assert {run_label(r, "variant") for r in runs} == {"drp", "scratch"}
    out = plot_runs([tmp_path / "runs"], tmp_path / "fig" / "curves.png", label_by="variant")
    assert out.is_file()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 5000
    std_out = plot_runs(runs[:3], tmp_path / "std.png", band="std")
    assert std_out.is_file()


def test_aggregate_mean_and_band_over_seeds():
    curves = [(np.array([0.0, 10.0]), np.array([0.0, 10.0])),
              (np.array([0.0, 10.0]), np.array([2.0, 30.0])),
              (np.array([0.0, 5.0]), np.array([4.0, 4.0]))]
    stats = aggregate(curves)
    np.testing.assert_array_equal(stats["x"], [0.0, 5.0, 10.0])
    np.testing.assert_allclose(stats["mean"], [2.0, (5 + 16 + 4) / 3, 20.0])
    np.testing.assert_array_equal(stats["n"], [3, 3, 2])
    np.testing.assert_allclose(stats["min"], [0.0, 4.0, 10.0])
    np.testing.assert_allclose(stats["max"], [4.0, 16.0, 30.0])


def test_missing_metric_and_missing_folder(tmp_path):
    run = write_run(tmp_path, "a-seed0", "drp", 0)
    with pytest.raises(ValueError, match="train/loss"):
        plot_runs([run], tmp_path / "x.png", metric="eval/return")
    with pytest.raises(ValueError, match="no such run folder"):
        plot_runs([tmp_path / "nope"], tmp_path / "x.png")


def test_label_by_a_key_no_run_has_is_an_error(tmp_path):
    write_run(tmp_path, "a-seed0", "drp", 0)
    with pytest.raises(ValueError, match=r"--label-by: no run's config has 'varaint'; .*variant"):
        plot_runs([tmp_path], tmp_path / "x.png", label_by="varaint")


def test_out_without_suffix_gets_png_and_a_folder_is_refused(tmp_path):
    write_run(tmp_path / "runs", "a-seed0", "drp", 0)
    out = plot_runs([tmp_path / "runs"], tmp_path / "out")
    assert out == tmp_path / "out.png" and out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="is a folder"):
        plot_runs([tmp_path / "runs"], tmp_path / "runs")
    with pytest.raises(ValueError, match="cannot write 'xyz' files"):
        plot_runs([tmp_path / "runs"], tmp_path / "curves.xyz")


def test_cli_prints_the_path_it_wrote(tmp_path, capsys, monkeypatch):
    from agents.apps.cli import main

    write_run(tmp_path / "runs", "a-seed0", "drp", 0)
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "runs", "--out", "out"]) == 0
    assert capsys.readouterr().out.strip() == "wrote out.png" and (tmp_path / "out.png").is_file()
    assert main(["plot", "runs", "--label-by", "varaint"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
