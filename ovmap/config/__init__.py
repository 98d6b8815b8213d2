"""Hydra structured-config schemas: a typo'd key or a wrong type fails when the config is composed.

Each option YAML under ``conf/<group>/`` starts with
``defaults: [/<group>_<name>_schema@_here_, _self_]`` (``/depth_schema@_here_`` where the schema is
named after its group): the schema is a dataclass built from the target class's constructor
signature (names, types and defaults), so the signature stays the one source of truth.

The schemas are stored at the root of the ConfigStore rather than inside the groups, so they are
not options of any group: ``ovmap --help`` lists only the real options and ``merge=merge_schema``
is not a valid choice. The leading ``/`` makes the path absolute; ``@_here_`` merges the schema
into the option's own package.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from collections.abc import Mapping
from dataclasses import field
from functools import cache
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from ovmap.errors import InputError, OvmapError
from ovmap.utils.params import Constraint, check_value, constraints_of

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
"""The Hydra config folder of the checkout (top-level ``conf/``)."""

_SIMPLE = (int, float, str, bool)

_CONSTRAINTS: dict[str, tuple[Mapping[str, Constraint], dict[str, Mapping[str, Constraint]]]] = {}
"""``_target_`` → the bounds and choices of its parameters (and of its nested records), as
``schema_of`` read them from the signature: what ``check_composed`` enforces."""


def _omegaconf_type(tp: Any) -> Any:
    """Maps an annotation to one OmegaConf can validate; anything else becomes ``Any``."""
    if tp in _SIMPLE:
        return tp
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin is typing.Literal:  # the choices are checked by check_composed
        kinds = {type(a) for a in args}
        return kinds.pop() if len(kinds) == 1 and next(iter(kinds)) in _SIMPLE else Any
    if origin in (typing.Union, types.UnionType):
        if len(args) == 1:
            inner = _omegaconf_type(args[0])
            if inner in _SIMPLE:
                return typing.Optional[inner]  # noqa: UP045 - OmegaConf wants typing.Optional
        return Any
    if origin in (list, tuple, typing.Sequence) or tp in (list, tuple):
        inner = typing.get_args(tp)
        if inner and all(a in _SIMPLE for a in inner if a is not Ellipsis):
            return list[inner[0]]
        return list[Any]
    if origin is dict or tp is dict:
        return dict[str, Any]
    return Any


def _default(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return field(default_factory=lambda v=list(value): list(v))
    if isinstance(value, dict):
        return field(default_factory=lambda v=dict(value): dict(v))
    if value is None or isinstance(value, _SIMPLE):
        return value
    return field(default_factory=lambda v=value: v)


def schema_of(
    target: type | typing.Callable,
    exclude: tuple[str, ...] = (),
    field_schemas: dict[str, type] | None = None,
) -> type:
    """A dataclass schema with ``_target_`` and one field per constructor parameter of ``target``.

    Parameters without a default are required (``???``); ``exclude`` names parameters filled in
    by the caller at instantiate time (e.g. injected models); ``field_schemas`` gives a nested
    dataclass schema to a parameter whose annotation is too loose to check (a dict of options).
    """
    field_schemas = field_schemas or {}
    hints = typing.get_type_hints(target.__init__ if inspect.isclass(target) else target)
    params = inspect.signature(target).parameters
    path = f"{target.__module__}.{target.__qualname__}"
    _CONSTRAINTS[path] = (
        constraints_of(target),
        {name: constraints_of(cls) for name, cls in field_schemas.items()},
    )
    fields: list[tuple] = [("_target_", str, field(default=path))]
    for name, p in params.items():
        if name in exclude or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        if name in field_schemas:
            nested = _mutable_schema(field_schemas[name])
            fields.append((name, nested, field(default_factory=nested)))
            continue
        tp = _omegaconf_type(hints.get(name, Any))
        if p.default is inspect.Parameter.empty:
            fields.append((name, tp, field(default="???")))
        else:
            fields.append((name, tp, _default(p.default)))
    return dataclasses.make_dataclass(f"{target.__name__}Conf", fields)


def register_constraints(target: type) -> None:
    """Registers the bounds and choices of a config target that has no schema of its own (a
    nested node's, e.g. ``embed.encoder``), so ``check_composed`` checks it too."""
    _CONSTRAINTS[f"{target.__module__}.{target.__qualname__}"] = (constraints_of(target), {})


def _mutable_schema(cls: type) -> type:
    """A non-frozen copy of dataclass ``cls`` (OmegaConf makes frozen dataclasses read-only)."""
    hints = typing.get_type_hints(cls)
    fields = [
        (f.name, _omegaconf_type(hints[f.name]), _default(f.default))
        for f in dataclasses.fields(cls)
    ]
    return dataclasses.make_dataclass(f"{cls.__name__}Conf", fields)


@dataclasses.dataclass
class EvalConf:
    """How a run is scored (``eval=`` group).

    Attributes:
        benchmark: ``class_agnostic``, ``scannet200`` or ``replica``.
        base: class list whose classes count as objects for ``class_agnostic``.
        uniform_scores: score every prediction 1.0, as OV-MAP and OpenMask3D do.
        template: CLIP prompt of the semantic benchmarks (each instance takes the best class).
        semantic_score: what a semantic prediction is ranked by when ``uniform_scores`` is
            false: ``instance`` (the map's score), ``similarity`` (its class's CLIP similarity)
            or ``product`` (``ovmap.semantic.semantic_scores``).
    """

    benchmark: str = "class_agnostic"
    base: str = "scannet200"
    uniform_scores: bool = True
    template: str = "a {} in a scene"
    semantic_score: str = "instance"


def live_schema() -> type:
    """The schema of ``ovmap-live``'s ``live:`` node (``conf/live.yaml``): typos and wrong types
    fail when the config is composed. Its settings are ``ovmap.live.settings.LiveSettings``'s
    fields; ``cloud`` is ``VoxelCloud``'s own schema, ``mesh`` ``TSDFMesh``'s (null = no mesh
    grown beside the cloud)."""
    from ovmap.live.settings import LiveSettings
    from ovmap.ops.tsdf import TSDFMesh
    from ovmap.ops.voxelmap import VoxelCloud

    cloud, mesh = schema_of(VoxelCloud), schema_of(TSDFMesh)
    hints = typing.get_type_hints(LiveSettings)
    fields = []
    for f in dataclasses.fields(LiveSettings):
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        fields.append((f.name, _omegaconf_type(hints[f.name]), _default(default)))
    fields.insert(-1, ("cloud", cloud, field(default_factory=cloud)))
    fields.insert(-1, ("mesh", typing.Optional[mesh], field(default=None)))  # noqa: UP045
    return dataclasses.make_dataclass("LiveConf", fields)


def check_composed(cfg: DictConfig, prefix: str = "") -> None:
    """Checks a composed config against the bounds and choices its targets' signatures declare
    (``Literal`` / ``Annotated[..., Range]``, ``ovmap.utils.params``), before anything is built:
    a bad value fails naming its key (``merge.threshold must be in (0, 1]; got 2.0``), as a
    typo'd key fails at compose. Every node whose ``_target_`` has a registered schema is
    checked, nested records too; a value whose interpolation cannot resolve yet is left to
    the constructor's own check (the same one).

    Raises:
        InputError: naming the key, the bound and the value.
    """
    from omegaconf import OmegaConf

    if not OmegaConf.is_dict(cfg):
        return
    register_configs()
    target = cfg.get("_target_") if "_target_" in cfg else None
    own, nested = _CONSTRAINTS.get(target, ({}, {})) if isinstance(target, str) else ({}, {})
    for key, value in _values(cfg, [str(k) for k in cfg]):
        name = f"{prefix}.{key}" if prefix else key
        if key in nested and OmegaConf.is_dict(value):
            check_fields_of(value, nested[key], name)
        elif OmegaConf.is_dict(value):
            check_composed(value, name)
        elif key in own:
            check_value(name, own[key], value)


def check_fields_of(node: DictConfig, constraints: Mapping[str, Constraint], prefix: str) -> None:
    """Checks the keys of one config node against ``constraints`` (a record's fields; the
    ``live:`` node's), naming each as ``<prefix>.<key>``."""
    for key, value in _values(node, [k for k in constraints if k in node]):
        check_value(f"{prefix}.{key}", constraints[key], value)


def _values(node: DictConfig, keys: list[str]):
    """(key, value) of ``node``'s set keys, lists as plain lists; a missing value (``???``) or
    one whose interpolation only the running job resolves is left out."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    for key in keys:
        if OmegaConf.is_missing(node, key):
            continue
        try:
            value = node[key]
        except OmegaConfBaseException:
            continue
        yield (
            key,
            (OmegaConf.to_container(value, resolve=True) if OmegaConf.is_list(value) else value),
        )


def build(node: DictConfig, what: str):
    """Instantiates a config node of this run's own composed config (Hydra's ``instantiate``);
    an ovmap error raised while Hydra builds it comes out as itself (not wrapped in Hydra's
    ``InstantiationException``), any other as an ``InputError`` naming ``what``.

    Never call it on a config read back from a file: ``ovmap.config.readback.rebuild`` checks
    and fits such a node first.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(node)
    except InstantiationException as exc:
        cause = exc.__cause__
        if isinstance(cause, OvmapError):
            raise cause from None
        target = node.get("_target_", "?") if isinstance(node, DictConfig) else "?"
        raise InputError(f"cannot build the {what} ({target}): {cause or exc}") from None


@cache
def register_configs() -> None:
    """Stores every schema at the root of Hydra's ConfigStore (idempotent).

    The root holds no config group, so ``--help`` lists none of them; each option YAML names its
    schema in its defaults list as ``/<name>@_here_``.
    """
    from ovmap.data.folder import FolderDataset
    from ovmap.data.replica import ReplicaDataset
    from ovmap.data.rosbag import RosbagDataset
    from ovmap.data.scannet import ScanNetDataset
    from ovmap.embed.stage import EmbedStage
    from ovmap.live.rerun_log import NullLogger, RerunLogger
    from ovmap.ops.lift import MaskFilter
    from ovmap.pipeline import (
        FrameBaselinePipeline,
        MaskClusteringPipeline,
        OVMapPipeline,
        SAM3DPipeline,
    )
    from ovmap.segment2d import PrecomputedSegmenter
    from ovmap.segment2d.sam import SamSegmenter
    from ovmap.stages import (
        ConsensusMergeStage,
        DepthStage,
        LiftStage,
        MaskClusteringStage,
        MergeStage,
        PostprocessStage,
        SAM3DMergeStage,
        ScoreStage,
        SuperpointStage,
        UnprojectLiftStage,
        VoteStage,
    )
    from ovmap.synthetic import SensorArtefacts, SimulatedSegmenter, SyntheticDataset

    cs = ConfigStore.instance()
    cs.store(
        name="dataset_synthetic_schema",
        node=schema_of(SyntheticDataset, field_schemas={"artefacts": SensorArtefacts}),
    )
    cs.store(name="dataset_scannet_schema", node=schema_of(ScanNetDataset))
    cs.store(name="dataset_replica_schema", node=schema_of(ReplicaDataset))
    cs.store(name="dataset_folder_schema", node=schema_of(FolderDataset))
    cs.store(name="dataset_rosbag_schema", node=schema_of(RosbagDataset))
    cs.store(name="segmenter_simulated_schema", node=schema_of(SimulatedSegmenter))
    cs.store(name="segmenter_precomputed_schema", node=schema_of(PrecomputedSegmenter))
    cs.store(name="segmenter_sam_schema", node=schema_of(SamSegmenter))
    cs.store(name="pipeline_frame_baseline_schema", node=schema_of(FrameBaselinePipeline))
    cs.store(name="pipeline_ovmap_schema", node=schema_of(OVMapPipeline))
    cs.store(name="pipeline_sam3d_schema", node=schema_of(SAM3DPipeline))
    cs.store(name="pipeline_maskclustering_schema", node=schema_of(MaskClusteringPipeline))
    cs.store(name="depth_schema", node=schema_of(DepthStage))
    cs.store(name="lift_projection_schema", node=schema_of(LiftStage))
    cs.store(
        name="lift_unproject_schema",
        node=schema_of(UnprojectLiftStage, field_schemas={"mask_filter": MaskFilter}),
    )
    cs.store(name="merge_schema", node=schema_of(MergeStage))
    cs.store(name="merge_sam3d_schema", node=schema_of(SAM3DMergeStage))
    cs.store(name="merge_maskclustering_schema", node=schema_of(MaskClusteringStage))
    cs.store(name="merge_consensus_schema", node=schema_of(ConsensusMergeStage))
    cs.store(name="superpoints_schema", node=schema_of(SuperpointStage))
    cs.store(name="vote_schema", node=schema_of(VoteStage))
    cs.store(name="postprocess_schema", node=schema_of(PostprocessStage))
    cs.store(name="score_schema", node=schema_of(ScoreStage))
    cs.store(name="eval_schema", node=EvalConf)
    cs.store(name="embed_clip_schema", node=schema_of(EmbedStage))
    cs.store(name="viz_none_schema", node=schema_of(NullLogger))
    cs.store(name="viz_rerun_schema", node=schema_of(RerunLogger))
    cs.store(name="live_schema", node=live_schema())
    from ovmap.embed.simulated import SimulatedEncoder

    # nested targets without a schema of their own: their bounds are still checked at compose
    register_constraints(SimulatedEncoder)
