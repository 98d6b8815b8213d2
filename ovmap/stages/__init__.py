"""Thin stage classes, one per paper step, built by Hydra from plain hyperparameters.

Each stage's output record is a dataclass defined beside it: ``LiftResult`` (lift),
``MergedGroups`` (merge), ``Superpoints`` (superpoints), ``VotedGroups`` (vote),
``PostprocessResult`` (postprocess), ``InstanceSupport`` (score), ``MaskClusteringResult``
(MaskClustering's whole merge). The depth stage and SAM3D's merge give bare (B, H, W)
depths and (N,) labels; CLIP features are ``ovmap.embed.stage.EmbedStage``.
"""

from ovmap.stages.depth import DepthStage
from ovmap.stages.lift import LiftResult, LiftStage, UnprojectLiftStage
from ovmap.stages.maskclustering import MaskClusteringResult, MaskClusteringStage
from ovmap.stages.merge import ConsensusMergeStage, MergedGroups, MergeStage
from ovmap.stages.postprocess import PostprocessResult, PostprocessStage
from ovmap.stages.sam3d import SAM3DMergeStage
from ovmap.stages.score import InstanceSupport, ScoreStage, SeenFrames
from ovmap.stages.superpoints import Superpoints, SuperpointStage
from ovmap.stages.vote import VotedGroups, VoteStage

__all__ = [
    "ConsensusMergeStage",
    "DepthStage",
    "InstanceSupport",
    "LiftResult",
    "LiftStage",
    "MaskClusteringResult",
    "MaskClusteringStage",
    "MergeStage",
    "MergedGroups",
    "PostprocessResult",
    "PostprocessStage",
    "SAM3DMergeStage",
    "ScoreStage",
    "SeenFrames",
    "SuperpointStage",
    "Superpoints",
    "UnprojectLiftStage",
    "VoteStage",
    "VotedGroups",
]
