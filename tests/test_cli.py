"""The ``drp`` command line: subcommands, bad input -> exit 2, plot end to end."""

import argparse
import dataclasses
import json

import pytest

from agents.apps.cli import build_parser, main
from agents.model.variants import VARIANTS
from drp_models.overrides import parse_assignments
from drp_models.runtime.run_folder import RunLogger


def subcommands(parser: argparse.ArgumentParser) -> set[str]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return set(actions[0].choices)


def test_parser_has_all_subcommands():
    names = subcommands(build_parser())
    assert {"preview", "extract", "videos", "pretrain", "finetune", "eval", "plot", "demo",
            "visualize"} <= names


def test_bad_variant_exits_2_with_the_list(capsys):
    code = main(["finetune", "--env", "DRP/Reach-v0", "--variant", "nope", "--steps", "10"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nope" in err
    for name in VARIANTS:
        assert name in err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["finetune", "--env", "DRP/Nope-v0", "--steps", "10", "--variant", "scratch"],
         "unknown environment"),
        (["finetune", "--env", "DRP/Reach-v0", "--steps", "10", "--pretrained", "/no/such"],
         "/no/such"),
        (["finetune", "--env", "DRP/Reach-v0", "--steps", "10", "--variant", "scratch",
          "--set", "oops"], "key=value"),
        (["eval", "--checkpoint", "/no/such/ckpt.pt", "--env", "DRP/Reach-v0"], "no checkpoint"),
        (["eval", "--env", "DRP/Reach-v0"], "--checkpoint"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_parse_overrides():
    assert parse_assignments(["prefill=50", "batch_size = 4", "rssm.deter=8"]) == {
        "prefill": "50", "batch_size": "4", "rssm.deter": "8"}


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "finetune" in capsys.readouterr().err


def test_plot_end_to_end(tmp_path, capsys):
    for seed in range(3):
        with RunLogger(tmp_path / "runs" / f"drp-reach-seed{seed}", {"variant": "drp"},
                       tensorboard=False) as logger:
            for step in (0, 500, 1000):
                logger.log(step, {"eval/score": step / 1000 + seed})
    out = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert out.is_file() and out.stat().st_size > 1000
    assert str(out) in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "runs"), "--out", str(out), "--metric", "x"]) == 2


TINY = ["--set", "prefill=20", "--set", "batch_size=2", "--set", "seq_len=8",
        "--set", "warmup_updates=1", "--set", "episode_steps=30", "--set", "eval_episode_steps=10",
        "--set", "eval_every=1000000", "--set", "eval_video=false"]


def test_finetune_tiny_budget_then_resume(tmp_path, capsys):
    logdir = tmp_path / "run"
    argv = ["finetune", "--env", "DRP/Reach-v0", "--variant", "scratch", "--seed", "0",
            "--logdir", str(logdir), "--eval-episodes", "1", "--quiet", *TINY]
    assert main([*argv, "--steps", "30"]) == 0
    out = capsys.readouterr().out
    assert "score" in out and (logdir / "metrics.jsonl").is_file()
    assert main([*argv, "--steps", "36"]) == 0  # same logdir: resumes at step 30
    out = capsys.readouterr().out
    assert "resuming" in out and "at env step 30" in out
    assert sorted(p.name for p in (logdir / "checkpoints").glob("step-*.pt"))[-1] == \
        "step-000000036.pt"
    assert main(["eval", "--checkpoint", str(logdir), "--episodes", "1"]) == 0
    assert "score" in capsys.readouterr().out


def test_finetune_without_pretrained_uses_the_variants_shipped_weights(tmp_path, capsys,
                                                                       monkeypatch):
    """No --pretrained: a new run loads the weights shipped for its variant (ipv: ipv-small-sim,
    recorded in the run's config); a variant whose bundle is not shipped is one line naming it
    and the shipped names, and leaves no run folder."""
    logdir = tmp_path / "ipv"
    argv = ["finetune", "--env", "DRP/Reach-v0", "--variant", "ipv", "--seed", "0", "--logdir",
            str(logdir), "--eval-episodes", "1", "--quiet", "--steps", "12", *TINY]
    assert main(argv) == 0
    capsys.readouterr()
    assert json.loads((logdir / "config.json").read_text())["pretrained"] == "ipv-small-sim"
    # every variant's bundle is shipped, so point one at a name that is not
    monkeypatch.setitem(VARIANTS, "no-coord-emb",
                        dataclasses.replace(VARIANTS["no-coord-emb"], weights="not-shipped-bundle"))
    missing = tmp_path / "no-coord-emb"
    assert main(["finetune", "--env", "DRP/Reach-v0", "--variant", "no-coord-emb", "--steps",
                 "12", "--logdir", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'not-shipped-bundle'" in err
    assert "ipv-small-sim" in err
    assert not missing.exists()
