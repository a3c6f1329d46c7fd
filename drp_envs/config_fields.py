"""One declaration of each config field's type and range, checked where the config is built.

A config dataclass states each field's type and range in its annotation, once::

    seq_len: PositiveInt = 50                       # an int >= 1
    discount: UnitFloat = 0.99                      # a number in [0, 1]
    episode_steps: PositiveInt | None = None        # None allowed
    z_grad: Annotated[str, OneOf(Z_GRADS)] = "stack"
    mode: Literal["local", "global"] = "local"      # a Literal is a choice too
    rssm: RSSMConfig = ...                          # a section: checked when it is built

and calls :func:`check_fields` first thing in its ``__post_init__``. Every way of making the
config (the Python API, ``--set field=value`` through :mod:`drp_models.overrides`, a config
read back from a run folder) then meets the same checks, each failure a one-line ``ValueError``
naming the field (``FinetuneConfig.grad_clip must be > 0, got -1.0``). Checks between fields
(divisibility, an order of two bounds) stay in the ``__post_init__`` after it.

Types are exact: an ``int`` field takes an integer (a NumPy one too, stored as ``int``), not
2.7 and not ``True``; a ``float`` field takes any real number but a bool or NaN (an int is
stored as ``float``); a ``bool`` field takes ``True``/``False``; a ``str`` field takes text.

A field counts as declared when its type is ``bool``, a ``Literal``, a section (a config
dataclass), or an ``Annotated`` type carrying a :class:`Range`, a :class:`OneOf` or
:class:`AnyText` (free text such as a path, checked where it is used). A bare ``int``,
``float`` or ``str`` has no range: :func:`undeclared_fields` names such fields, and the tests
walk every config with it, so that a field added without a declaration cannot go unnoticed.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))


@dataclass(frozen=True)
class Range:
    """The numbers a field takes: ``low``/``high`` bounds (None: unbounded), each closed unless
    ``low_open``/``high_open``."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies in the range (NaN never does)."""
        if math.isnan(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else
                                      value > self.high):
            return False
        return True

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            return (f"in {'(' if self.low_open else '['}{_number(self.low)}, "
                    f"{_number(self.high)}{')' if self.high_open else ']'}")
        if self.low is not None:
            return f"{'>' if self.low_open else '>='} {_number(self.low)}"
        if self.high is not None:
            return f"{'<' if self.high_open else '<='} {_number(self.high)}"
        return "any number"


@dataclass(frozen=True)
class OneOf:
    """The values a field takes, listed."""

    choices: tuple

    def __str__(self) -> str:
        return f"one of {self.choices}"


@dataclass(frozen=True)
class AnyText:
    """Free text (a path, a device name), checked where it is used; ``what`` says what it is."""

    what: str = "text"


PositiveInt = Annotated[int, Range(low=1)]
NonNegativeInt = Annotated[int, Range(low=0)]
PositiveFloat = Annotated[float, Range(low=0, low_open=True)]
NonNegativeFloat = Annotated[float, Range(low=0)]
UnitFloat = Annotated[float, Range(0, 1)]  # [0, 1]
PositiveUnitFloat = Annotated[float, Range(0, 1, low_open=True)]  # (0, 1]
UnitFloatBelowOne = Annotated[float, Range(0, 1, high_open=True)]  # [0, 1)
Text = Annotated[str, AnyText()]

_KIND_NAMES = {bool: "a bool (true or false)", int: "an int", float: "a number", str: "text"}


@dataclass(frozen=True)
class FieldSpec:
    """What a config field's annotation declares: its ``kind`` (``bool``, ``int``, ``float``,
    ``str`` or a section's class), whether None is allowed, and its range or choices.
    ``declared`` is False for a bare ``int``, ``float`` or ``str`` (no range given)."""

    name: str
    kind: type
    optional: bool = False
    range: Range | None = None
    choices: tuple | None = None
    text: AnyText | None = None

    @property
    def declared(self) -> bool:
        """Whether the annotation says which values the field takes."""
        if self.kind is bool or dataclasses.is_dataclass(self.kind):
            return True
        return self.range is not None or self.choices is not None or self.text is not None

    def _kind_name(self) -> str:
        if dataclasses.is_dataclass(self.kind):
            return f"a {self.kind.__name__}"
        return _KIND_NAMES.get(self.kind, self.kind.__name__)

    def check(self, value: Any, where: str) -> Any:
        """``value`` if the field takes it (an int of a float field as float, NumPy scalars as
        Python ones), else a one-line ValueError naming ``where``."""
        none = " (or None)" if self.optional else ""
        if value is None:
            if self.optional:
                return None
            raise ValueError(f"{where} must be {self._kind_name()}, got None")
        converted = self._convert(value)
        if converted is _WRONG:
            shown = repr(value)
            shown = shown if len(shown) <= 80 else shown[:77] + "..."
            kind = self._kind_name() + (" or None" if self.optional else "")
            raise ValueError(f"{where} must be {kind}, got {type(value).__name__} {shown}")
        if self.choices is not None and converted not in self.choices:
            raise ValueError(f"{where} must be one of {self.choices}{none}, got {value!r}")
        if self.range is not None and not self.range.contains(converted):
            raise ValueError(f"{where} must be {self.range}{none}, got {value!r}")
        return converted

    def _convert(self, value: Any) -> Any:
        kind = self.kind
        is_bool = isinstance(value, bool | np.bool_)
        if kind is bool:
            return bool(value) if is_bool else _WRONG
        if kind is int:
            return int(value) if isinstance(value, numbers.Integral) and not is_bool else _WRONG
        if kind is float:
            if not isinstance(value, numbers.Real) or is_bool or math.isnan(float(value)):
                return _WRONG
            return float(value)
        return value if isinstance(value, kind) else _WRONG


_WRONG = object()  # a value of the wrong type


def _spec(name: str, hint: Any) -> FieldSpec:
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        optional = type(None) in args
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:  # a union of several types: no single kind to check
            return FieldSpec(name, object, optional)
        hint = rest[0]
    extras: tuple = ()
    if typing.get_origin(hint) is Annotated:
        hint, *found = typing.get_args(hint)
        extras = tuple(found)
    if typing.get_origin(hint) is typing.Literal:
        choices = typing.get_args(hint)
        return FieldSpec(name, type(choices[0]), optional, choices=choices)
    spec = FieldSpec(name, hint if isinstance(hint, type) else object, optional)
    for extra in extras:
        if isinstance(extra, Range):
            spec = dataclasses.replace(spec, range=extra)
        elif isinstance(extra, OneOf):
            spec = dataclasses.replace(spec, choices=tuple(extra.choices))
        elif isinstance(extra, AnyText):
            spec = dataclasses.replace(spec, text=extra)
    return spec


@functools.cache
def field_specs(cls: type) -> dict[str, FieldSpec]:
    """``{field: FieldSpec}`` of the config dataclass ``cls``, from its annotations."""
    hints = typing.get_type_hints(cls, include_extras=True)
    return {f.name: _spec(f.name, hints[f.name]) for f in dataclasses.fields(cls)}


def undeclared_fields(cls: type) -> list[str]:
    """The fields of ``cls`` whose annotation gives no range or choices (see the module
    docstring)."""
    return [name for name, spec in field_specs(cls).items() if not spec.declared]


def check_fields(config: Any) -> None:
    """Check every field of the config dataclass ``config`` against its declaration (a one-line
    ValueError ``<Class>.<field> must be ..., got ...``) and store the checked values (an int of a
    float field as float). Call it first in ``__post_init__``; frozen dataclasses too."""
    label = type(config).__name__
    for name, spec in field_specs(type(config)).items():
        value = getattr(config, name)
        checked = spec.check(value, f"{label}.{name}")
        if checked is not value:
            object.__setattr__(config, name, checked)


__all__ = ["AnyText", "FieldSpec", "NonNegativeFloat", "NonNegativeInt", "OneOf",
           "PositiveFloat", "PositiveInt", "PositiveUnitFloat", "Range", "Text", "UnitFloat",
           "UnitFloatBelowOne", "check_fields", "field_specs", "undeclared_fields"]
