"""The benchmarks (ScanNet200, Replica, class-agnostic): which classes are evaluated, and how."""

from __future__ import annotations

from dataclasses import dataclass

from eval.classes import SCANNET200_EXCLUDED, replica_classes, scannet200_classes
from eval.errors import EvalInputError

AGNOSTIC_CLASS_ID = 0
"""Label of the single class-agnostic class; no valid GT class has id 0, so nothing collides."""

SPLITS = ("head", "common", "tail")
"""ScanNet200 frequency splits, in report order."""

BENCHMARK_NAMES = ("scannet200", "replica", "class_agnostic")
AGNOSTIC_BASES = ("scannet200", "replica")


@dataclass(frozen=True)
class Benchmark:
    """What one benchmark evaluates.

    Attributes:
        name: ``scannet200``, ``replica`` or ``class_agnostic``.
        class_ids: (C,) evaluated class ids, in report order.
        class_names: (C,) their names.
        splits: (C,) frequency split of each class (``head`` / ``common`` / ``tail``), or None.
        agnostic: every valid GT instance and every prediction is relabelled to the one class.
        gt_class_ids: class ids whose GT counts (vertices of other classes are void); the base
            benchmark's classes when ``agnostic``, else ``class_ids`` (the default when empty).
        base: the base benchmark of a class-agnostic one, else None.
    """

    name: str
    class_ids: tuple[int, ...]
    class_names: tuple[str, ...]
    splits: tuple[str, ...] | None = None
    agnostic: bool = False
    gt_class_ids: tuple[int, ...] = ()
    base: str | None = None

    def __post_init__(self):
        if len(self.class_ids) != len(self.class_names) or len(set(self.class_ids)) != len(
            self.class_ids
        ):
            raise EvalInputError(
                f"benchmark {self.name!r}: class_ids must be unique and match class_names; got "
                f"{len(self.class_ids)} ids ({len(set(self.class_ids))} unique) and "
                f"{len(self.class_names)} names"
            )
        if self.splits is not None and len(self.splits) != len(self.class_ids):
            raise EvalInputError(
                f"benchmark {self.name!r}: splits must have one entry per class "
                f"({len(self.class_ids)}); got {len(self.splits)}"
            )
        if self.agnostic and len(self.class_ids) != 1:
            raise EvalInputError(
                f"benchmark {self.name!r}: an agnostic benchmark has one class; "
                f"got {len(self.class_ids)}"
            )
        if not self.gt_class_ids:
            object.__setattr__(self, "gt_class_ids", tuple(self.class_ids))

    @property
    def agnostic_label(self) -> int | None:
        """The class every instance is relabelled to, or None for a semantic benchmark."""
        return self.class_ids[0] if self.agnostic else None


def _scannet200() -> Benchmark:
    classes = [c for c in scannet200_classes() if c.name not in SCANNET200_EXCLUDED]
    return Benchmark(
        name="scannet200",
        class_ids=tuple(c.id for c in classes),
        class_names=tuple(c.name for c in classes),
        splits=tuple(c.split for c in classes),
    )


def _replica() -> Benchmark:
    classes = replica_classes()
    return Benchmark(
        name="replica",
        class_ids=tuple(c.id for c in classes),
        class_names=tuple(c.name for c in classes),
    )


def get_benchmark(name: str, base: str = "scannet200") -> Benchmark:
    """Builds a benchmark by name.

    Args:
        name: ``scannet200`` (198 classes: the 200 minus wall and floor, with head / common /
            tail splits; train-only classes stay in and get NaN without GT), ``replica``
            (48 classes) or ``class_agnostic``.
        base: for ``class_agnostic`` only, the benchmark whose classes count as GT
            (``scannet200`` or ``replica``); ignored otherwise.

    Returns:
        The benchmark.

    Example:
        >>> len(get_benchmark("scannet200").class_ids), get_benchmark("class_agnostic").class_names
        (198, ('object',))
    """
    if name == "scannet200":
        return _scannet200()
    if name == "replica":
        return _replica()
    if name == "class_agnostic":
        if base not in AGNOSTIC_BASES:
            raise EvalInputError(
                f"class_agnostic base must be one of {', '.join(AGNOSTIC_BASES)}; got {base!r}"
            )
        return Benchmark(
            name="class_agnostic",
            class_ids=(AGNOSTIC_CLASS_ID,),
            class_names=("object",),
            agnostic=True,
            gt_class_ids=get_benchmark(base).class_ids,
            base=base,
        )
    raise EvalInputError(
        f"unknown benchmark {name!r}; expected one of {', '.join(BENCHMARK_NAMES)}"
    )
