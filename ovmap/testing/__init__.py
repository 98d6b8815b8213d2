"""Helpers for testing ovmap code (and your own stages): a simulated CUDA device, the
pipeline variants every device check runs, scene transforms and scene writers (a ``Scene`` written
in ScanNet's, Replica's or the own-folder layout, or as a ROS bag)."""

import contextlib
import logging
from collections.abc import Iterator

from ovmap.testing.fake_cuda import DeviceMismatch, FakeCuda, FakeCudaTensor, fake_cuda
from ovmap.testing.scenes import upscale_color
from ovmap.testing.writers import (
    RosbagWriter,
    write_folder_scene,
    write_replica_scene,
    write_rosbag,
    write_scannet_scene,
)

PIPELINE_VARIANTS: list[list[str]] = [
    [],
    ["depth=raw"],
    ["depth=synthetic"],
    ["merge.rule=min_ratio", "merge.threshold=0.5", "merge.compare=ge"],
    ["depth.rule=fill_holes"],
    ["lift=unproject"],
    ["lift=unproject_released"],
    ["experiment=baseline_sam3d"],
    ["experiment=baseline_sam3d_ensemble"],
    ["superpoints=none"],
    ["superpoints=precomputed"],
    ["postprocess.knn_smoothing_k=5"],
    ["experiment=frame_baseline"],
    ["experiment=ovmap_paper"],
]
"""Hydra overrides (on top of the framework's default config: the projection lift, OR 0.3, the
DBSCAN post-processing) covering every
stage option that runs different code on a device: each depth mode and supplement rule, both
lifts (and the unprojection lift's released cleanup), each merge ratio, each superpoint source,
kNN smoothing, the frame baseline, SAM3D as released (with and without its ensemble) and
``ovmap_paper`` (the paper's lift with the release's float64 cleanup, kNN-80 post)."""


@contextlib.contextmanager
def root_log_handlers_kept() -> Iterator[None]:
    """Puts the root logger's handlers and level back after the block, closing any handler
    added in it: Hydra replaces them on each in-process ``ovmap`` run, and none may outlive the
    test's captured stream or run folder."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        yield
    finally:
        for handler in root.handlers:
            if handler not in handlers:
                handler.close()
        root.handlers[:] = handlers
        root.setLevel(level)


def torch_ops(overrides: list[str]) -> list[str]:
    """``overrides`` plus what makes a CPU run use the tensor ops a GPU runs, instead of the
    numba CPU kernels (``depth.backend``, ``lift.backend``, ``postprocess.dbscan_backend``): a
    CPU map to compare a GPU map with bit for bit. (The kernels project in float64, the tensor
    ops in float32, so the two differ at a few pixel-boundary points.)

    Example:
        >>> torch_ops(["lift=unproject"])
        ['lift=unproject', 'depth.backend=torch', 'postprocess.dbscan_backend=kdtree']
    """
    extra = ["depth.backend=torch", "postprocess.dbscan_backend=kdtree"]
    unproject = ("lift=unproject", "experiment=ovmap_paper", "experiment=ovmap_reference")
    if not any(o.startswith(unproject) for o in overrides):
        extra.insert(1, "lift.backend=torch")
    return [*overrides, *extra]


__all__ = [
    "PIPELINE_VARIANTS",
    "DeviceMismatch",
    "FakeCuda",
    "FakeCudaTensor",
    "RosbagWriter",
    "fake_cuda",
    "torch_ops",
    "upscale_color",
    "write_folder_scene",
    "write_replica_scene",
    "write_rosbag",
    "write_scannet_scene",
]
