"""Thin stage classes, one per paper step, built by Hydra from plain hyperparameters."""

from ovmap.stages.depth import DepthStage
from ovmap.stages.lift import LiftStage, UnprojectLiftStage
from ovmap.stages.merge import MergeStage
from ovmap.stages.postprocess import PostprocessStage
from ovmap.stages.sam3d import SAM3DMergeStage
from ovmap.stages.superpoints import SuperpointStage
from ovmap.stages.vote import VoteStage

__all__ = [
    "DepthStage",
    "LiftStage",
    "MergeStage",
    "PostprocessStage",
    "SAM3DMergeStage",
    "SuperpointStage",
    "UnprojectLiftStage",
    "VoteStage",
]
