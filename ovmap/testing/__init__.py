"""Helpers for testing ovmap code (and your own stages): a simulated CUDA device, the
pipeline variants every device check runs, scene transforms and scene writers (a ``Scene`` written
in ScanNet's, Replica's or the own-folder layout)."""

from ovmap.testing.fake_cuda import DeviceMismatch, FakeCuda, FakeCudaTensor, fake_cuda
from ovmap.testing.scenes import upscale_colour
from ovmap.testing.writers import write_folder_scene, write_replica_scene, write_scannet_scene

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
]
"""Hydra overrides (on top of ``experiment=ovmap_paper``) covering every stage option that runs
different code on a device: each depth mode and supplement rule, both lifts (and the
unprojection lift's released cleanup), each merge ratio, each superpoint source, kNN
smoothing, the frame baseline and SAM3D as released (with and without its ensemble)."""

__all__ = [
    "PIPELINE_VARIANTS",
    "DeviceMismatch",
    "FakeCuda",
    "FakeCudaTensor",
    "fake_cuda",
    "upscale_colour",
    "write_folder_scene",
    "write_replica_scene",
    "write_scannet_scene",
]
