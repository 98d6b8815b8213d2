"""``ovmap.utils.params``: bounds and choices read from annotations, refused with the key.

These are consistency tests of the checking machinery (our own rules, not a peer's)."""

from dataclasses import dataclass
from typing import Annotated, Literal

import pytest

from ovmap.errors import InputError
from ovmap.utils.params import (
    AtLeastOne,
    Metres,
    Range,
    Share,
    check,
    check_fields,
    checked,
    choices,
    constraint,
    constraints_of,
)

Rule = Literal["paper", "fill_holes"]


class _Stage:
    @checked("stage")
    def __init__(
        self,
        rule: Rule = "paper",
        radius: Metres = 0.03,
        share: Share | None = None,
        count: AtLeastOne = 2,
        sizes: Annotated[tuple[float, ...], Range(ge=0)] = (1.0,),
        free: float = 1.0,
    ):
        self.rule, self.radius = rule, radius


@dataclass(frozen=True)
class _Record:
    eps: Metres = 0.1
    order: Literal["a", "b"] = "a"

    def __post_init__(self):
        check_fields(self, "lift.record")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"rule": "fill"}, "stage.rule must be one of paper, fill_holes; got 'fill'"),
        ({"rule": True}, "stage.rule must be one of paper, fill_holes; got True"),
        ({"radius": 0.0}, "stage.radius must be > 0 metres; got 0.0"),
        ({"radius": float("nan")}, "stage.radius must be > 0 metres; got nan"),
        ({"radius": "3cm"}, "stage.radius must be a number > 0 metres; got '3cm'"),
        ({"radius": True}, "stage.radius must be a number > 0 metres; got True"),
        ({"share": 1.5}, r"stage.share must be in \(0, 1\]; got 1.5"),
        ({"count": 0}, "stage.count must be an int >= 1; got 0"),
        ({"count": 2.5}, "stage.count must be an int >= 1; got 2.5"),
        ({"sizes": (1.0, -1.0)}, r"stage.sizes must be >= 0; got \(1.0, -1.0\)"),
    ],
)
def test_a_bad_argument_is_refused_naming_its_key(kwargs, message):
    with pytest.raises(InputError, match=f"^{message}$"):
        _Stage(**kwargs)


def test_good_arguments_pass_and_none_passes_an_optional_bound():
    stage = _Stage("fill_holes", 0.5, share=None, count=3, sizes=[0.0, 2.0], free=-7.0)
    assert (stage.rule, stage.radius) == ("fill_holes", 0.5)
    _Stage(radius=float("inf"), share=1.0)  # an open upper side takes inf


def test_the_decorated_signature_is_the_original():
    import inspect

    assert list(inspect.signature(_Stage).parameters) == [
        "rule", "radius", "share", "count", "sizes", "free",
    ]  # fmt: skip
    assert set(constraints_of(_Stage)) == {"rule", "radius", "share", "count", "sizes"}


def test_a_dataclass_record_checks_its_fields():
    assert _Record().eps == 0.1
    with pytest.raises(InputError, match=r"^lift.record.order must be one of a, b; got 'c'$"):
        _Record(order="c")
    with pytest.raises(InputError, match=r"^lift.record.eps must be > 0 metres; got -1$"):
        _Record(eps=-1)


def test_finite_bounds_refuse_inf():
    scale = Annotated[float, Range(gt=0, finite=True)]
    assert check("dataset.depth_scale", scale, 1000) == 1000
    with pytest.raises(InputError, match="must be a finite number > 0; got inf"):
        check("dataset.depth_scale", scale, float("inf"))


def test_choices_and_constraint_of_aliases():
    assert choices(Rule) == ("paper", "fill_holes")
    assert choices(Literal[Rule, "none"]) == ("paper", "fill_holes", "none")
    assert constraint(Share | None).optional
    with pytest.raises(TypeError):
        constraint(float)
    with pytest.raises(TypeError):
        choices(int)
