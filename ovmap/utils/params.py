"""A setting's bounds and choices, declared once in its signature.

A constructor says what it accepts in its annotations: ``Literal["paper", "fill_holes"]`` for a
choice, ``Annotated[float, Range(gt=0)]`` for a bounded number (``Annotated[int, Range(ge=1)]``
also refuses a float or a bool). ``@checked("depth")`` on ``__init__`` refuses a bad argument
with the key it is set by (``depth.splat_scale must be > 0; got -1``); ``check_fields`` does
the same for a dataclass's fields in its ``__post_init__``. The config schemas read the same
annotations (``ovmap.config.schema_of``), so a composed config is checked, naming its key,
before anything is built (``ovmap.config.check_composed``).

Example:
    >>> class Stage:
    ...     @checked("stage")
    ...     def __init__(self, rule: Literal["a", "b"] = "a", size: Annotated[int, Range(ge=1)] = 2):
    ...         self.rule, self.size = rule, size
    >>> Stage(size=0)
    Traceback (most recent call last):
    ...
    ovmap.errors.InputError: stage.size must be an int >= 1; got 0
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal

from ovmap.errors import InputError

__all__ = [
    "AtLeastOne",
    "Backend",
    "Constraint",
    "Count",
    "DepthScale",
    "Fraction",
    "Int",
    "Metres",
    "NonNegative",
    "Positive",
    "Range",
    "Share",
    "check",
    "check_fields",
    "check_value",
    "checked",
    "choices",
    "constraint",
    "constraints_of",
]


@dataclasses.dataclass(frozen=True)
class Range:
    """Bounds of a number setting, as ``Annotated`` metadata.

    Attributes:
        ge, gt, le, lt: the bounds (None = none on that side). A NaN fails every bound;
            ``inf`` passes an open upper side.
        finite: refuse ``inf`` and ``-inf`` too.
        what: a word for the message (``metres``), after the bound.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    finite: bool = False
    what: str = ""

    def describe(self) -> str:
        """The bounds in words (``> 0``, ``in (0, 1]``; neither ``finite`` nor ``what``)."""
        low = ("[", self.ge) if self.ge is not None else ("(", self.gt)
        high = ("]", self.le) if self.le is not None else (")", self.lt)
        if low[1] is not None and high[1] is not None:
            parts = [f"in {low[0]}{_fmt(low[1])}, {_fmt(high[1])}{high[0]}"]
        else:
            parts = [
                f"{op} {_fmt(bound)}"
                for op, bound in ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
                if bound is not None
            ]
        return " and ".join(parts)

    def holds(self, value: float) -> bool:
        """Whether ``value`` is within the bounds (never for NaN)."""
        if math.isnan(value) or (self.finite and math.isinf(value)):
            return False
        return (
            (self.ge is None or value >= self.ge)
            and (self.gt is None or value > self.gt)
            and (self.le is None or value <= self.le)
            and (self.lt is None or value < self.lt)
        )


Int = Annotated[int, Range()]
"""An int setting (a float or a bool is refused), with no bound."""

Count = Annotated[int, Range(ge=0)]
"""An int >= 0."""

AtLeastOne = Annotated[int, Range(ge=1)]
"""An int >= 1."""

Positive = Annotated[float, Range(gt=0)]
"""A number > 0."""

NonNegative = Annotated[float, Range(ge=0)]
"""A number >= 0."""

Metres = Annotated[float, Range(gt=0, what="metres")]
"""A length: > 0 metres."""

Fraction = Annotated[float, Range(ge=0, le=1)]
"""A share in [0, 1]."""

Share = Annotated[float, Range(gt=0, le=1)]
"""A share in (0, 1]."""

DepthScale = Annotated[float, Range(gt=0, finite=True)]
"""Depth image units per metre (ScanNet 1000)."""

Backend = Literal["auto", "numba", "torch"]
"""How an op with a numba kernel runs: ``auto`` (the kernel on the CPU, tensor ops on a GPU),
``numba`` or ``torch`` (the tensor ops on the CPU too)."""


def _fmt(bound: float) -> str:
    return str(int(bound)) if float(bound).is_integer() else str(bound)


@dataclasses.dataclass(frozen=True)
class Constraint:
    """What one parameter accepts: a set of choices or a ``Range`` over ``int``/``float``
    values (a list or tuple value is checked element by element), maybe None."""

    choices: tuple | None = None
    bounds: Range | None = None
    number: type | None = None  # int or float: the value's kind for a bounded setting
    optional: bool = False

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is refused, in words after the key (``must be > 0``), or None."""
        if value is None and self.optional:
            return None
        if self.choices is not None:
            # True == 1: a bool passes only among bool choices
            kind_differs = isinstance(value, bool) != any(isinstance(c, bool) for c in self.choices)
            if kind_differs or value not in self.choices:
                return f"must be one of {', '.join(map(str, self.choices))}"
            return None
        if self.bounds is None:
            return None
        kind = "an int" if self.number is int else "a number"
        if self.bounds.finite:
            kind = "a finite int" if self.number is int else "a finite number"
        limits = self.bounds.describe()
        what = f" {self.bounds.what}" if self.bounds.what else ""
        full = f"{kind} {limits}".rstrip() + what
        values = value if isinstance(value, list | tuple) else [value]
        for v in values:
            wrong_kind = isinstance(v, bool) or not isinstance(v, numbers.Real)
            if wrong_kind or (self.number is int and not isinstance(v, numbers.Integral)):
                return f"must be {full}"
            if not self.bounds.holds(float(v)):
                plain = self.number is not int and not self.bounds.finite and limits
                return f"must be {limits + what if plain else full}"
        return None


def choices(alias: Any) -> tuple:
    """The values of a ``Literal`` alias (maybe inside ``Optional``), in order.

    Example:
        >>> choices(Literal["paper", "fill_holes"])
        ('paper', 'fill_holes')
    """
    if typing.get_origin(alias) is Literal:
        return typing.get_args(alias)
    if typing.get_origin(alias) in (typing.Union, types.UnionType):
        return tuple(v for a in typing.get_args(alias) for v in choices(a))
    raise TypeError(f"not a Literal: {alias!r}")


def _constraint(tp: Any) -> Constraint | None:
    optional = False
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        if len(args) != 1:
            return None
        tp = args[0]
    if typing.get_origin(tp) is Literal:
        return Constraint(choices=typing.get_args(tp), optional=optional)
    if typing.get_origin(tp) is Annotated:
        base, *meta = typing.get_args(tp)
        bounds = next((m for m in meta if isinstance(m, Range)), None)
        if bounds is None:
            return None
        inner = typing.get_args(base)
        number = inner[0] if typing.get_origin(base) in (list, tuple) and inner else base
        return Constraint(bounds=bounds, number=int if number is int else float, optional=optional)
    return None


@functools.cache
def constraints_of(target: Callable) -> Mapping[str, Constraint]:
    """Parameter (or dataclass field) name → ``Constraint`` for every annotated one of
    ``target`` (a class: its ``__init__``; a dataclass: its fields)."""
    fn = target.__init__ if inspect.isclass(target) else target
    hints = typing.get_type_hints(fn, include_extras=True)
    if dataclasses.is_dataclass(target):
        hints = typing.get_type_hints(target, include_extras=True)
    found = {name: _constraint(tp) for name, tp in hints.items() if name != "return"}
    return types.MappingProxyType({k: c for k, c in found.items() if c is not None})


def constraint(alias: Any) -> Constraint:
    """The ``Constraint`` an annotation declares (a ``Literal`` or ``Annotated[.., Range]``
    alias, maybe ``| None``)."""
    found = _constraint(alias)
    if found is None:
        raise TypeError(f"declares no bound or choice: {alias!r}")
    return found


def check(key: str, alias: Any, value: Any) -> Any:
    """``value`` if it satisfies the annotation ``alias`` declares; else ``InputError`` naming
    ``key`` (for a function taking the setting by value, e.g. an op's own check).

    Example:
        >>> check("merge.threshold", Annotated[float, Range(gt=0, le=1)], 0.3)
        0.3
    """
    check_value(key, constraint(alias), value)
    return value


def check_value(key: str, constraint: Constraint, value: Any) -> None:
    """Raises ``InputError`` naming ``key`` when ``value`` does not satisfy ``constraint``."""
    problem = constraint.problem(value)
    if problem is not None:
        raise InputError(f"{key} {problem}; got {value!r}")


def checked(prefix: str) -> Callable:
    """Decorates a constructor (or any function): its ``Literal`` and ``Range``-annotated
    arguments are checked before it runs, a bad one raising ``InputError`` as
    ``<prefix>.<name> must be ...; got ...``."""

    def wrap(fn: Callable) -> Callable:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def inner(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            for name, constraint in constraints_of(fn).items():
                if name in bound.arguments:
                    check_value(f"{prefix}.{name}", constraint, bound.arguments[name])
            return fn(*args, **kwargs)

        return inner

    return wrap


def check_fields(record: Any, prefix: str) -> None:
    """Checks a dataclass instance's annotated fields (call it from ``__post_init__``)."""
    for name, constraint in constraints_of(type(record)).items():
        check_value(f"{prefix}.{name}", constraint, getattr(record, name))
