"""Every field of every config declares its type and range once, and every way of building the
config checks it: a value outside the range or of the wrong type is a one-line ValueError that
names the field, by the Python API and by ``--set field=value`` (nested sections too)."""

import dataclasses

import numpy as np
import pytest

from agents.model.config import FinetuneConfig, FinetunePerformance
from drp_envs.atomic import AtomicConfig
from drp_envs.config_fields import PositiveInt, field_specs, undeclared_fields
from drp_models.config import DAEConfig, ImageConfig, ModelConfig, RSSMConfig
from drp_models.overrides import override
from drp_models.pretrain_config import PretrainConfig, PretrainPerformance

CONFIGS = (FinetuneConfig, FinetunePerformance, PretrainConfig, PretrainPerformance, ModelConfig,
           DAEConfig, RSSMConfig, ImageConfig, AtomicConfig)


def test_every_field_of_every_config_declares_its_type_and_range():
    missing = [f"{cls.__name__}.{name}" for cls in CONFIGS for name in undeclared_fields(cls)]
    assert not missing, ("config fields without a declaration of their type and range (annotate "
                         f"them as drp_envs.config_fields describes): {', '.join(missing)}")


def test_a_bare_type_counts_as_undeclared():
    @dataclasses.dataclass
    class Example:
        ranged: PositiveInt = 1
        bare: int = 1
        flag: bool = True

    assert undeclared_fields(Example) == ["bare"]


def bad_values(spec) -> list:
    """A value of the wrong type and, where the field has a range or choices, values outside
    it."""
    kind = spec.kind
    if dataclasses.is_dataclass(kind):
        return [{"not": "a config"}]
    out = [{bool: 2, int: 2.5, float: "many", str: 3}[kind]]
    if kind is int:
        out.append(True)
    if spec.choices is not None:
        out.append("not-a-choice" if kind is str else max(spec.choices) + 1)
    bounds = spec.range
    if bounds is not None:
        step = 1 if kind is int else 0.5
        if bounds.low is not None:
            out.append(kind(bounds.low) if bounds.low_open else kind(bounds.low) - step)
        if bounds.high is not None:
            out.append(kind(bounds.high) if bounds.high_open else kind(bounds.high) + step)
    if kind is float:
        out.append(float("nan"))
    return out


FIELDS = [(cls, name) for cls in CONFIGS for name in field_specs(cls)]


def _one_line_naming(err: pytest.ExceptionInfo, name: str) -> None:
    message = str(err.value)
    assert name in message and "\n" not in message, message


@pytest.mark.parametrize("cls, name", FIELDS, ids=[f"{c.__name__}.{n}" for c, n in FIELDS])
def test_a_value_outside_the_declaration_is_refused_naming_the_field(cls, name):
    spec = field_specs(cls)[name]
    assert spec.declared
    values = bad_values(spec)
    if spec.kind in (int, float) or spec.choices is not None:
        assert len(values) > 1 + (spec.kind is int), f"{name}: no value outside its range tried"
    for value in values:
        with pytest.raises(ValueError) as err:  # the Python API
            cls(**{name: value})
        _one_line_naming(err, f"{cls.__name__}.{name}")
        if dataclasses.is_dataclass(spec.kind):
            continue
        if spec.kind is str and value == 3:
            continue  # "3" is valid text
        text = "true" if value is True else str(value)
        with pytest.raises(ValueError) as err:  # --set name=value: read by type, then checked
            override(cls(), {name: text})
        _one_line_naming(err, name)


@pytest.mark.parametrize("name", [n for n in field_specs(FinetuneConfig)
                                  if n not in ("rssm", "performance")])
def test_finetune_for_env_checks_every_field(name):
    for value in bad_values(field_specs(FinetuneConfig)[name]):
        with pytest.raises(ValueError) as err:
            FinetuneConfig.for_env("DRP/Reach-v0", "tiny", **{name: value})
        _one_line_naming(err, name)


SECTIONS = [(FinetuneConfig, "rssm", RSSMConfig),
            (FinetuneConfig, "performance", FinetunePerformance),
            (PretrainConfig, "performance", PretrainPerformance), (ModelConfig, "dae", DAEConfig),
            (ModelConfig, "rssm", RSSMConfig), (ModelConfig, "image", ImageConfig)]


@pytest.mark.parametrize("owner, section, cls", SECTIONS,
                         ids=[f"{o.__name__}.{s}" for o, s, _ in SECTIONS])
def test_nested_sections_are_checked_through_set(owner, section, cls):
    for name, spec in field_specs(cls).items():
        for value in bad_values(spec):
            text = "true" if value is True else str(value)
            with pytest.raises(ValueError) as err:
                override(owner(), {f"{section}.{name}": text})
            _one_line_naming(err, name)


def test_values_of_the_right_type_are_stored_as_their_field_type():
    cfg = FinetuneConfig.for_env("DRP/Reach-v0", "tiny", beta_s=2, batch_size=np.int64(3),
                                 eval_video=np.bool_(False), episode_steps="none")
    assert type(cfg.beta_s) is float and cfg.beta_s == 2.0
    assert type(cfg.batch_size) is int and cfg.batch_size == 3
    assert cfg.eval_video is False and cfg.episode_steps is None
    assert FinetuneConfig.from_dict(cfg.to_dict()) == cfg
    atomic = AtomicConfig(min_distance=2)  # frozen dataclasses are normalised too
    assert type(atomic.min_distance) is float
    assert PretrainConfig.from_dict(PretrainConfig(data="x").to_dict()).data == "x"


@pytest.mark.parametrize("overrides, needle", [
    ({"grad_clip": -1}, "FinetuneConfig.grad_clip must be > 0, got -1"),
    ({"beta_s": -1.0}, "FinetuneConfig.beta_s must be >= 0, got -1.0"),
    ({"batch_size": 2.7}, "FinetuneConfig.batch_size must be an int, got float 2.7"),
    ({"seq_len": 4.5}, "FinetuneConfig.seq_len must be an int, got float 4.5"),
    ({"return_norm_low": 0.9, "return_norm_high": 0.1}, "must be below return_norm_high"),
])
def test_the_values_the_issue_found(overrides, needle):
    """grad_clip=-1 flipped every gradient, beta_s=-1 maximised the KL, batch_size=2.7 and
    seq_len=4.5 failed deep inside a run: each is now refused where the config is made."""
    with pytest.raises(ValueError, match=needle.replace("(", r"\(")):
        FinetuneConfig.for_env("DRP/Reach-v0", "tiny", **overrides)


def test_pretrain_config_from_dict_names_an_unknown_key():
    with pytest.raises(ValueError, match=r"unknown keys \['nope'\]"):
        PretrainConfig.from_dict({**PretrainConfig().to_dict(), "nope": 1})
