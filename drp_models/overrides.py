"""One way to change a config from outside: ``section.field=value``, and options made from fields.

A config is a dataclass whose fields are plain values or sections (dataclass-valued fields, one
level deep: ``ModelConfig.dae``, ``FinetuneConfig.rssm``). ``field=value`` sets a plain field of
the config itself, ``section.field=value`` one of a section. Every command takes them the same
way, as repeated ``--set`` options::

    drp pretrain ... --set dae.dim=32 --set kl_weight=0.5       (the model config)
    drp finetune ... --set rssm.deter=200 --set prefill=50     (the fine-tuning config)

Values given as text are read by the field's type: int (``1e5`` too), float, bool
(``true/false``, ``1/0``, ``yes/no``, ``on/off``), str, or None (``none``, ``null``) for an
optional field; other values are taken as they are. The config is rebuilt once with every
assignment, so its own checks (``__post_init__``) judge the result.

:func:`add_field_options` makes the ``--field-name`` options of a config's plain fields, with
their types and defaults, their help from the class docstring's ``Attributes:`` section.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")
_NONE = ("none", "null", "")


def parse_assignments(pairs: Sequence[str], where: str = "--set") -> dict[str, str]:
    """``["key=value", ...]`` -> ``{"key": "value"}`` (values stay text; later keys win)."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{where} expects key=value, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def section_names(cls: type) -> tuple[str, ...]:
    """The sections of a config class: its dataclass-valued fields."""
    hints = _hints(cls)
    return tuple(f.name for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name]))


def plain_fields(cls: type) -> dict[str, Any]:
    """``{name: type}`` of the fields of a config class that are not sections."""
    hints = _hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)
            if not dataclasses.is_dataclass(hints[f.name])}


def parse_value(key: str, value: Any, kind: Any, where: str = "--set") -> Any:
    """``value`` read as the field type ``kind`` when it is text (see the module docstring);
    ValueError naming the assignment when it cannot be."""
    if not isinstance(value, str):
        return value
    union = typing.get_origin(kind) in (typing.Union, types.UnionType)
    kinds = typing.get_args(kind) if union else (kind,)
    if typing.get_origin(kind) is typing.Literal:  # a choice of texts: checked by the config
        kinds = tuple({type(choice) for choice in typing.get_args(kind)})
    text = value.strip()
    if type(None) in kinds and text.lower() in _NONE:
        return None
    if bool in kinds:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
    try:
        literal = json.loads(text)
    except ValueError:
        literal = text
    if int in kinds and isinstance(literal, int) and not isinstance(literal, bool):
        return literal
    if (int in kinds and isinstance(literal, float) and literal.is_integer()
            and "e" in text.lower()):
        return int(literal)
    if float in kinds and isinstance(literal, int | float) and not isinstance(literal, bool):
        return float(literal)
    if str in kinds:
        return literal if isinstance(literal, str) else text
    names = " or ".join(getattr(k, "__name__", str(k)) for k in kinds)
    raise ValueError(f"{where} {key}={value}: expected {names}, got "
                     f"{type(literal).__name__} {literal!r}".lstrip())


def _either(names: Iterable[str]) -> str:
    names = list(names)
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def override(config: Any, assignments: Mapping[str, Any], where: str = "--set") -> Any:
    """A copy of the config dataclass ``config`` with ``assignments`` (``{"field": value,
    "section.field": value}``) applied; an unknown section or field, or a value of the wrong
    type, is a ValueError naming it."""
    cls = type(config)
    sections, plain = section_names(cls), plain_fields(cls)
    prefix = f"{where} " if where else ""
    top: dict[str, Any] = {}
    parts: dict[str, dict[str, Any]] = {}
    for key, value in assignments.items():
        part, _, name = key.rpartition(".")
        if part and part not in sections:
            raise ValueError(f"{prefix}{key}: the section must be {_either(sections)}"
                             if sections else f"{prefix}{key}: {cls.__name__} has no sections")
        owner = type(getattr(config, part)) if part else cls
        fields = plain_fields(owner) if part else plain
        if name not in fields:
            label = f"{cls.__name__}.{part}" if part else cls.__name__
            raise ValueError(f"{prefix}{key}: unknown field of {label}; its fields: "
                             f"{', '.join(sorted(fields))}")
        parsed = parse_value(key, value, fields[name], where)
        if part:
            parts.setdefault(part, {})[name] = parsed
        else:
            top[name] = parsed
    for part, values in parts.items():
        top[part] = dataclasses.replace(getattr(config, part), **values)
    return dataclasses.replace(config, **top) if top else config


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict (a config's ``asdict``) with dotted keys: ``{"rssm.deter": 200, ...}``."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def field_docs(cls: type) -> dict[str, str]:
    """``{field: text}`` from the ``Attributes:`` section of a class docstring (Google style:
    ``name: text``, continued on more-indented lines)."""
    doc = cls.__doc__ or ""
    if "Attributes:" not in doc:
        return {}
    docs: dict[str, list[str]] = {}
    current, indent = None, 0
    for line in doc.split("Attributes:", 1)[1].splitlines()[1:]:
        match = re.match(r"^(\s+)(\w+):\s*(.*)$", line)
        if match and (current is None or len(match.group(1)) <= indent):
            indent, current = len(match.group(1)), match.group(2)
            docs[current] = [match.group(3)]
        elif line.strip() and current is not None:
            docs[current].append(line.strip())
        elif not line.strip() and current is not None:
            break
    return {name: " ".join(parts) for name, parts in docs.items()}


def add_field_options(parser: argparse.ArgumentParser, cls: type, skip: Iterable[str] = (),
                      choices: Mapping[str, Sequence[Any]] | None = None,
                      required: Iterable[str] = ()) -> None:
    """A ``--field-name`` option for each plain field of the config class ``cls`` (but
    ``skip``): read by the field's type, the field's default as its default, bools as
    ``--name/--no-name``; ``choices`` and ``required`` as argparse has them."""
    docs, choices, required = field_docs(cls), dict(choices or {}), set(required)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    for name, kind in plain_fields(cls).items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        default = defaults[name]
        help_text = docs.get(name, "")
        if not (name in required or default is None or default is dataclasses.MISSING):
            help_text = f"{help_text} (default {default})".strip()
        if kind is bool:
            parser.add_argument(flag, dest=name, default=default, help=help_text,
                                action=argparse.BooleanOptionalAction)
            continue
        parser.add_argument(flag, dest=name, default=default, help=help_text,
                            choices=choices.get(name), required=name in required,
                            type=lambda text, n=name, k=kind: _option_value(n, text, k))


def _option_value(name: str, text: str, kind: Any) -> Any:
    try:
        return parse_value(name, text, kind, where="")
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def field_values(args: argparse.Namespace, cls: type, skip: Iterable[str] = ()
                 ) -> dict[str, Any]:
    """The values of the options :func:`add_field_options` made, as keyword arguments."""
    return {name: getattr(args, name) for name in plain_fields(cls) if name not in skip}
