"""The embed stage: per-instance CLIP features from image crops of the instance's views."""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from ovmap.data.types import Scene
from ovmap.embed.clip import ClipEncoder
from ovmap.embed.views import DEPTH_TOL, ViewCrops, best_view_crops, topk_view_crops
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.scatter import scatter_sum

log = logging.getLogger(__name__)


class EmbedStage:
    """Instance features = mean of the L2-normalised CLIP features of its crops, renormalised.

    Args:
        encoder: the CLIP encoder (``load_open_clip(...)`` or any ``ClipEncoder``).
        views: ``"best"`` = the paper's best-scoring view (``InstanceMap.best_view``);
            ``"topk"`` = the released code's top-k frames by visible points.
        top_k: views per instance for ``"topk"`` (OpenMask3D: 5).
        levels: multi-level crops per view (OpenMask3D: 3).
        expand: box expansion per level (OpenMask3D: 0.1).
        batch_size: crops per forward pass.
        min_points: visible instance points a view needs to give a crop.
        depth_tol: occlusion tolerance (metres) of the visibility test; None = off.
        preprocess_workers: threads that preprocess (resize, normalise) the next batches' crops
            while the model encodes the current one; 0 = one after the other in this thread.
            Preprocessing costs about 2.4 ms a crop on one core, so with a GPU, whose model
            takes far less, use 4–8. Features do not depend on it.

    Instances without any crop (no best view, or too few visible points) get an all-zero
    feature: their similarity to every query is 0.
    """

    def __init__(
        self,
        encoder: ClipEncoder,
        views: str = "best",
        top_k: int = 5,
        levels: int = 1,
        expand: float = 0.1,
        batch_size: int = 64,
        min_points: int = 5,
        depth_tol: float | None = DEPTH_TOL,
        preprocess_workers: int = 0,
    ):
        if views not in ("best", "topk"):
            raise InputError(f"views must be 'best' or 'topk'; got {views!r}")
        if isinstance(preprocess_workers, bool) or not (
            isinstance(preprocess_workers, int) and preprocess_workers >= 0
        ):
            raise InputError(f"preprocess_workers must be an int >= 0; got {preprocess_workers!r}")
        if batch_size < 1 or top_k < 1 or levels < 1:
            raise InputError(
                f"batch_size, top_k and levels must be >= 1; got {batch_size}, {top_k}, {levels}"
            )
        self.encoder = encoder
        self.views = views
        self.top_k = top_k
        self.levels = levels
        self.expand = expand
        self.batch_size = batch_size
        self.min_points = min_points
        self.depth_tol = depth_tol
        self.preprocess_workers = preprocess_workers

    def crops(self, imap: InstanceMap, scene: Scene) -> ViewCrops:
        """The crops the stage embeds, each shrunk by the encoder as it is cut."""
        kw = dict(
            levels=self.levels,
            expand=self.expand,
            min_points=self.min_points,
            depth_tol=self.depth_tol,
            shrink=self.encoder.shrink,
        )
        if self.views == "best":
            return best_view_crops(imap, scene.frames, **kw)
        return topk_view_crops(imap, scene.frames, k=self.top_k, **kw)

    @torch.no_grad()
    def encode_crops(self, crops: list[Tensor]) -> Tensor:
        """(M, C) float32 CPU features of M crops, ``batch_size`` crops per forward pass."""
        out = [
            self.encoder.encode_images(batch.to(self.encoder.device)).float().cpu()
            for batch in self._batches(crops)
        ]
        if not out:
            return torch.zeros((0, self.encoder.dim), dtype=torch.float32)
        return torch.cat(out)

    def _batches(self, crops: list[Tensor]) -> Iterator[Tensor]:
        """Preprocessed crops stacked ``batch_size`` at a time; with workers, the next two
        batches are being preprocessed while the caller encodes one."""
        chunks = [crops[s : s + self.batch_size] for s in range(0, len(crops), self.batch_size)]
        if self.preprocess_workers == 0:
            for chunk in chunks:
                yield torch.stack([self.encoder.preprocess(c) for c in chunk])
            return
        with ThreadPoolExecutor(self.preprocess_workers, thread_name_prefix="ovmap-crops") as pool:
            pending: deque = deque()
            for chunk in chunks:
                pending.append([pool.submit(self.encoder.preprocess, c) for c in chunk])
                if len(pending) > 2:
                    yield torch.stack([f.result() for f in pending.popleft()])
            while pending:
                yield torch.stack([f.result() for f in pending.popleft()])

    @torch.no_grad()
    def __call__(self, imap: InstanceMap, scene: Scene) -> Tensor:
        """(K, C) float32 L2-normalised features (zero rows for instances without crops)."""
        vc = self.crops(imap, scene)
        feats = torch.nn.functional.normalize(self.encode_crops(vc.crops), dim=-1)
        k = imap.num_instances
        summed = scatter_sum(feats, vc.instance, k)
        out = torch.nn.functional.normalize(summed, dim=-1)  # zero rows stay zero
        missing = k - int(torch.unique(vc.instance).numel())
        if missing:
            log.info("embed: %d of %d instances have no visible crop (zero feature)", missing, k)
        return out
