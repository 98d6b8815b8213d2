"""The product: an instance map of a scene (per-point instance ids, scores, features), saved as .npz."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import check_tensor
from ovmap.errors import InputError
from ovmap.query import QueryHit, TextEncoder, query_map, require_features, text_encoder_for
from ovmap.utils.io import atomic_path

MAP_FORMAT_VERSION = 1


@dataclass
class InstanceMap:
    """Instances of one scene over its cloud P (K instances, N points, C feature channels).

    Attributes:
        scene_name: the scene's id.
        points: (N, 3) float32 scene cloud, metres (kept so the map answers queries alone).
        colors: (N, 3) uint8 per-point colours.
        point_instance: (N,) int64 instance of each point, -1 = none; instances are 0..K-1.
        scores: (K,) float32 confidence of each instance.
        features: (K, C) float32 L2-normalised open-vocabulary features, or None.
        best_view: (K,) int64 frame index of each instance's best view (paper eq. 5), -1 = unknown.
        best_label: (K,) int64 id of the 2D mask (in that frame's label image, 1..M) that gave
            the best view, -1 = unknown.
        config: the resolved config that produced the map.
        provenance: free-form facts (package version, dataset, timings).
    """

    scene_name: str
    points: Tensor
    colors: Tensor
    point_instance: Tensor
    scores: Tensor
    features: Tensor | None = None
    best_view: Tensor | None = None
    best_label: Tensor | None = None
    config: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"instance map {self.scene_name}"
        check_tensor("points", self.points, (None, 3), (torch.float32,), where)
        n = self.points.shape[0]
        check_tensor("colors", self.colors, (n, 3), (torch.uint8,), where)
        check_tensor("point_instance", self.point_instance, (n,), (torch.int64,), where)
        check_tensor("scores", self.scores, (None,), (torch.float32,), where)
        k = self.scores.shape[0]
        if n and (int(self.point_instance.min()) < -1 or int(self.point_instance.max()) >= k):
            raise InputError(f"{where}: point_instance must lie in -1..{k - 1} for {k} instances")
        if self.features is not None:
            check_tensor("features", self.features, (k, None), (torch.float32,), where)
        if self.best_view is None:
            self.best_view = torch.full((k,), -1, dtype=torch.int64)
        check_tensor("best_view", self.best_view, (k,), (torch.int64,), where)
        if self.best_label is None:
            self.best_label = torch.full((k,), -1, dtype=torch.int64)
        check_tensor("best_label", self.best_label, (k,), (torch.int64,), where)

    @property
    def num_instances(self) -> int:
        """K."""
        return int(self.scores.shape[0])

    def instance_sizes(self) -> Tensor:
        """(K,) int64 points per instance."""
        ids = self.point_instance[self.point_instance >= 0]
        return torch.bincount(ids, minlength=self.num_instances)

    def masks(self) -> Tensor:
        """(K, N) bool, one row per instance (dense: for evaluation and export of one scene)."""
        ids = torch.arange(self.num_instances, dtype=torch.int64)
        return self.point_instance.unsqueeze(0) == ids.unsqueeze(1)

    def query(
        self, texts: list[str], top_k: int = 5, encoder: TextEncoder | None = None
    ) -> list[list[QueryHit]]:
        """Instances best matching each text (see ``ovmap.query.query_map``).

        Args:
            texts: query texts.
            top_k: hits per text.
            encoder: a CLIP text encoder; None = the one named by ``self.config["embed"]``
                (loaded with ``ovmap.embed.clip.load_open_clip``).

        Returns:
            Per text, a list of ``ovmap.query.QueryHit``, best first.
        """
        require_features(self)  # before loading a CLIP model for nothing
        if encoder is None:
            encoder = text_encoder_for(self.config)
        return query_map(self, texts, encoder, top_k)

    def save(self, path: str | Path) -> Path:
        """Writes the map to ``path`` (.npz) atomically and returns the path."""
        path = Path(path)
        if path.suffix != ".npz":
            raise InputError(f"instance maps are saved as .npz; got {path.name}")
        arrays = {
            "format_version": np.array(MAP_FORMAT_VERSION),
            "scene_name": np.array(self.scene_name),
            "points": self.points.cpu().numpy(),
            "colors": self.colors.cpu().numpy(),
            "point_instance": self.point_instance.cpu().numpy(),
            "scores": self.scores.cpu().numpy(),
            "best_view": self.best_view.cpu().numpy(),
            "best_label": self.best_label.cpu().numpy(),
            "config_json": np.array(json.dumps(self.config, default=str)),
            "provenance_json": np.array(json.dumps(self.provenance, default=str)),
        }
        if self.features is not None:
            arrays["features"] = self.features.cpu().numpy()
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> InstanceMap:
        """Reads a map written by ``save``; a missing or foreign file is an ``InputError``."""
        path = Path(path)
        if not path.is_file():
            raise InputError("no instance map file here", path=path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as exc:  # numpy raises several types for a corrupt archive
            raise InputError(f"not a readable .npz instance map ({exc})", path=path) from exc
        missing = {"format_version", "points", "point_instance", "scores"} - data.keys()
        if missing:
            raise InputError(f"not an ovmap instance map: missing {sorted(missing)}", path=path)
        version = int(data["format_version"])
        if version > MAP_FORMAT_VERSION:
            raise InputError(
                f"map format version {version} is newer than this ovmap reads ({MAP_FORMAT_VERSION})",
                path=path,
            )
        return cls(
            scene_name=str(data["scene_name"]),
            points=torch.from_numpy(data["points"]),
            colors=torch.from_numpy(data["colors"]),
            point_instance=torch.from_numpy(data["point_instance"]),
            scores=torch.from_numpy(data["scores"]),
            features=torch.from_numpy(data["features"]) if "features" in data else None,
            best_view=torch.from_numpy(data["best_view"]),
            best_label=torch.from_numpy(data["best_label"]) if "best_label" in data else None,
            config=json.loads(str(data["config_json"])),
            provenance=json.loads(str(data["provenance_json"])),
        )
