"""The run folder of ``ovmap-live`` (``LiveFolder``) and the name of its latest snapshot, which
``ovmap-view`` follows."""

from __future__ import annotations

from pathlib import Path

from ovmap.map import InstanceMap
from ovmap.utils.io import write_json_atomic

LATEST = "latest.npz"
"""The name of the last snapshot in ``<run>/live/`` (``status.json``'s ``map``)."""


class LiveFolder:
    """The run folder of ``ovmap-live``: ``live/latest.npz`` (the last snapshot, rewritten
    atomically at each) with ``live/status.json`` (frames done, instances, answers; ``done``
    at the end), ``maps/<scene>.npz`` (the final map, with its config) and ``metrics.json``.

    Args:
        root: the run folder (made if missing).
        scene: the scene streamed.
    """

    def __init__(self, root: str | Path, scene: str):
        self.root = Path(root)
        self.scene = scene
        (self.root / "live").mkdir(parents=True, exist_ok=True)
        (self.root / "maps").mkdir(parents=True, exist_ok=True)

    @property
    def latest(self) -> Path:
        return self.root / "live" / LATEST

    @property
    def status(self) -> Path:
        return self.root / "live" / "status.json"

    def write_snapshot(self, imap: InstanceMap) -> None:
        """Saves ``imap`` as the latest snapshot."""
        imap.save(self.latest)

    def write_status(self, frames: int, of: int, imap: InstanceMap, answers: dict, done=False):
        """Writes ``status.json`` for the snapshot ``imap`` after ``frames`` of ``of`` frames."""
        write_json_atomic(
            self.status,
            {
                "scene": self.scene,
                "frames": frames,
                "of": of,
                "instances": imap.num_instances,
                "points": int(imap.points.shape[0]),
                "map": LATEST,
                "answers": answers,
                **({"done": True} if done else {}),
            },
        )

    def write_final(self, imap: InstanceMap) -> None:
        """Saves the final map as ``maps/<scene>.npz`` and as the latest snapshot."""
        imap.save(self.root / "maps" / f"{self.scene}.npz")
        imap.save(self.latest)

    def write_metrics(self, metrics: dict) -> None:
        write_json_atomic(self.root / "metrics.json", metrics)
