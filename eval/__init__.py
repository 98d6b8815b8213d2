"""ScanNet-protocol instance-segmentation evaluation (AP / AP50 / AP25), independent of ovmap."""

from eval.api import EvalResult, EvalScene, evaluate
from eval.benchmarks import Benchmark, get_benchmark
from eval.errors import EvalInputError, EvalWarning

__all__ = [
    "Benchmark",
    "EvalInputError",
    "EvalResult",
    "EvalScene",
    "EvalWarning",
    "evaluate",
    "get_benchmark",
]
