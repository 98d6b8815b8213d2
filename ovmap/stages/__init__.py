"""Thin stage classes, one per paper step, built by Hydra from plain hyperparameters."""

from ovmap.stages.lift import LiftStage

__all__ = ["LiftStage"]
