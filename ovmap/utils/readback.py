"""Configs read back from files are data, never code: the checks every reader runs.

A map (``config_json``), a run folder (``config.yaml``, Hydra's ``.hydra/config.yaml``) or a live
run's snapshot carries the resolved config that made it, ``_target_`` nodes included. Those files
travel (a map in a mail, a run folder on a shared disk), so whoever reads one back must never
call what its ``_target_`` names: Hydra's ``instantiate`` of a crafted node can chain any
importable callables (``pathlib.Path.write_text``, ``torch.load(weights_only=False)``, ...).

Every config read back goes through ``check_readback`` (``InstanceMap.load`` and the viewer's run
config call it), which refuses, naming the file:

- a ``_target_`` that is not one of this project's own classes for that place in the config
  (``TARGETS``: ``dataset._target_`` must be a dataset class, ``embed.encoder._target_`` the CLIP
  loader, ...), or a ``_target_`` at any other place (inside ``dataset.preset_overrides``, in a
  list, at the root);
- Hydra's other special keys (``_args_``, ``_partial_``, ``_recursive_``, ``_convert_``), which no
  config of this project uses;
- an interpolation that calls a resolver (``${oc.env:HOME}``, ``${now:...}``); plain node
  references (``${device}``, as Hydra's ``.hydra/config.yaml`` keeps them) are resolved here.

A node that is rebuilt (the viewer rebuilds the map's dataset to show its ground truth and
frames) additionally goes through ``ovmap.config.readback.rebuild``: the node is merged onto the
target's registered structured-config schema, so an unknown key or a wrongly typed value is
refused before anything is built, and only then instantiated.

This module imports nothing of ovmap but its errors, so the map's own loader can run it.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

from ovmap.errors import InputError

DATASETS = (
    "ovmap.synthetic.dataset.SyntheticDataset",
    "ovmap.data.scannet.ScanNetDataset",
    "ovmap.data.replica.ReplicaDataset",
    "ovmap.data.folder.FolderDataset",
    "ovmap.data.rosbag.RosbagDataset",
)
STAGES: dict[str, tuple[str, ...]] = {
    "depth": ("ovmap.stages.depth.DepthStage",),
    "lift": ("ovmap.stages.lift.LiftStage", "ovmap.stages.lift.UnprojectLiftStage"),
    "merge": (
        "ovmap.stages.merge.MergeStage",
        "ovmap.stages.sam3d.SAM3DMergeStage",
        "ovmap.stages.merge.ConsensusMergeStage",
        "ovmap.stages.maskclustering.MaskClusteringStage",
    ),
    "superpoints": ("ovmap.stages.superpoints.SuperpointStage",),
    "vote": ("ovmap.stages.vote.VoteStage",),
    "postprocess": ("ovmap.stages.postprocess.PostprocessStage",),
    "score": ("ovmap.stages.score.ScoreStage",),
}
TARGETS: dict[str, tuple[str, ...]] = {
    "dataset": DATASETS,
    "segmenter": (
        "ovmap.synthetic.segmenter.SimulatedSegmenter",
        "ovmap.segment2d.precomputed.PrecomputedSegmenter",
        "ovmap.segment2d.sam.SamSegmenter",
    ),
    "pipeline": (
        "ovmap.pipeline.OVMapPipeline",
        "ovmap.pipeline.SAM3DPipeline",
        "ovmap.pipeline.FrameBaselinePipeline",
        "ovmap.pipeline.MaskClusteringPipeline",
    ),
    **STAGES,
    **{f"pipeline.{stage}": targets for stage, targets in STAGES.items()},
    "embed": ("ovmap.embed.stage.EmbedStage",),
    "embed.encoder": ("ovmap.embed.clip.load_open_clip", "ovmap.embed.simulated.SimulatedEncoder"),
    "embed.sam": ("ovmap.embed.remask.load_point_masker",),
    "viz": ("ovmap.live.rerun_log.NullLogger", "ovmap.live.rerun_log.RerunLogger"),
    "live.cloud": ("ovmap.ops.voxelmap.VoxelCloud",),
    "live.mesh": ("ovmap.ops.tsdf.TSDFMesh",),
}
"""Where in a config a ``_target_`` may stand (the node's dotted path) and what it may name: the
targets of this project's own config groups (``conf/``), and nothing else."""

SCALARS: dict[str, tuple[type, ...]] = {
    "eval": (Mapping,),
    "eval.benchmark": (str,),
    "eval.base": (str,),
    "eval.template": (str,),
    "embed": (Mapping,),
    "embed.encoder": (Mapping,),
    **{f"embed.{k}": (str,) for k in ("model", "pretrained", "checkpoint", "cache_dir")},
    **{f"embed.encoder.{k}": (str,) for k in ("model", "pretrained", "checkpoint", "cache_dir")},
}
"""Values that readers of a map use without rebuilding a node (the benchmark its labels are
named from, the CLIP model its queries load): their types, None aside."""

HYDRA_KEYS = ("_args_", "_partial_", "_recursive_", "_convert_")
"""Hydra's special keys besides ``_target_``: no config of this project uses them."""

_INTERPOLATION = re.compile(r"\$\{([^{}]*)\}")
_NODE_REFERENCE = re.compile(r"[A-Za-z_.][\w.\[\]-]*")


def check_readback(config: object, path: str | Path | None = None, *, what: str = "config"):
    """Refuses a config read back from a file unless it is plain data this project could have
    written (see the module doc); returns it unchanged.

    Args:
        config: the parsed config (JSON / YAML data).
        path: the file it was read from (named in every error).
        what: what the config is, for messages (``the map's config``).

    Raises:
        InputError: a foreign or misplaced ``_target_``, another Hydra special key, a resolver
            interpolation, or a config that is not a mapping; the message names the file, the
            key's place and what it held.
    """
    if not isinstance(config, Mapping):
        raise InputError(f"{what} is not a mapping (got {type(config).__name__})", path=path)
    _walk(config, "", path, what)
    for key, types in SCALARS.items():  # the plain values readers use without a schema
        node: object = config
        for part in key.split("."):
            node = node.get(part) if isinstance(node, Mapping) else None
        if node is not None and not isinstance(node, types):
            raise InputError(
                f"{what}: `{key}` must be {' or '.join(t.__name__ for t in types)}; got {node!r}",
                path=path,
            )
    return config


def _walk(node: object, where: str, path, what: str) -> None:
    if isinstance(node, Mapping):
        for key, value in node.items():
            key_s = str(key)
            place = f"{where}.{key_s}" if where else key_s
            if key_s == "_target_":
                _check_target(value, where, path, what)
            elif key_s in HYDRA_KEYS:
                raise InputError(
                    f"refusing {what}: `{place}` is a Hydra instantiation key, which no ovmap "
                    "config uses (a config read back is data, never code)",
                    path=path,
                )
            else:
                _walk(value, place, path, what)
    elif isinstance(node, list | tuple):
        for i, value in enumerate(node):
            _walk(value, f"{where}[{i}]", path, what)
    elif isinstance(node, str):
        calls = [i for i in _INTERPOLATION.findall(node) if not _NODE_REFERENCE.fullmatch(i)]
        if calls or "${" in _INTERPOLATION.sub("", node):  # a resolver, or nested / unclosed
            raise InputError(
                f"refusing {what}: `{where}` holds the interpolation {node!r}, which calls "
                "a resolver (only plain references like ${{device}} are read back)",
                path=path,
            )


def _check_target(value: object, where: str, path, what: str) -> None:
    allowed = TARGETS.get(where)
    shown = f"`{where}._target_`" if where else "a `_target_` at the config's root"
    if allowed is None:
        raise InputError(
            f"refusing {what}: {shown} ({value!r}) stands where no ovmap config has one "
            "(a config read back is data, never code)",
            path=path,
        )
    if value not in allowed:
        raise InputError(
            f"refusing {what}: {shown} is {value!r}, not one of ovmap's own "
            f"({', '.join(allowed)}); a config read back is data, never code",
            path=path,
        )


def resolved(config: Mapping, path: str | Path | None = None, *, what: str = "config") -> dict:
    """``check_readback``, then the config with its node references resolved, as plain data.

    Raises:
        InputError: as ``check_readback``; or a reference that does not resolve.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    check_readback(config, path, what=what)
    try:
        return OmegaConf.to_container(OmegaConf.create(dict(config)), resolve=True)
    except OmegaConfBaseException as exc:
        raise InputError(f"{what} does not resolve: {exc}", path=path) from None
