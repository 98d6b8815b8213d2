"""The embed stage: per-instance CLIP features from image crops of the instance's views.

The last stage of a run, after the pipeline: it takes the ``InstanceMap`` (its ``best_view``
and ``best_label``, the winners of eq. 5 carried through the merge; the score is computed in
``ovmap.ops.lift.mask_scores``) and the scene's frames, and gives the (K, C) features that
``ovmap.run`` stores as ``InstanceMap.features``.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Annotated, Literal

import torch
from torch import Tensor

from ovmap.data.types import Scene
from ovmap.embed.clip import ClipEncoder
from ovmap.embed.remask import PointPromptMasker
from ovmap.embed.views import (
    DEPTH_TOLERANCE,
    REPRESENTATIVE_MASKS,
    VIS_THRESHOLD,
    Crop,
    ViewCrops,
    best_view_crops,
    mask_view_crops,
    representative_masks,
    topk_view_crops,
)
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.scatter import scatter_sum
from ovmap.segment2d.base import Segmenter
from ovmap.utils.params import AtLeastOne, Count, Metres, Range, checked, choices

log = logging.getLogger(__name__)

EmbedViews = Literal["best", "topk", "masks"]
VIEWS = choices(EmbedViews)
"""``embed.views``: the paper's best view, the released OpenMask3D extractor, MaskClustering's."""


class EmbedStage:
    """Instance features = mean of the L2-normalised CLIP features of its crops, renormalised.

    Like the other stages it is built from plain hyperparameters with its model injected
    (``encoder``, ``sam``), and one call maps its inputs to its output:
    ``stage(imap, scene, segmenter) -> (K, C) features``; ``crops`` and ``encode_crops`` are
    its two steps, callable alone.

    Args:
        encoder: the CLIP encoder (``load_open_clip(...)`` or any ``ClipEncoder``).
        views: ``"best"`` = the paper's best-scoring view (``InstanceMap.best_view``);
            ``"topk"`` = the released code's extractor (OpenMask3D's): the top-k frames by
            distinct visible depth pixels, SAM re-masking, multi-level crops
            (``ovmap.embed.views``); ``"masks"`` = MaskClustering's: each object's
            representative 2D masks (listed by a ``pipeline=maskclustering`` map), each cut at
            ``levels`` levels around the mask's box, padded to a white square
            (``ovmap.embed.views.mask_view_crops``); needs ``segmenter`` in the call.
        crop: for ``"best"``: ``"mask_box"`` = the box of the best 2D mask (the paper's "crops
            corresponding to the g mask area"), ``"mask_box_masked"`` = that box with pixels
            outside the mask black, ``"points"`` = the box of the visible projected points.
            The mask crops need ``segmenter`` in the call.
        top_k: views per instance for ``"topk"`` (OpenMask3D: 5).
        levels: multi-level crops per view; None = the policy's own (``"best"`` 1, the paper's
            single crop; ``"topk"`` 3, OpenMask3D's; ``"masks"`` 3, MaskClustering's).
        expand: box expansion per level (OpenMask3D and MaskClustering: 0.1).
        batch_size: crops per forward pass.
        min_points: visible instance points a points' box needs (``"best"`` only).
        depth_tolerance: one-sided occlusion tolerance (metres) of the points' boxes; None = off.
        vis_threshold: ``"topk"``'s two-sided ``|depth − z|`` visibility test, metres (the
            released config's 0.3; OpenMask3D's own 0.2).
        sam: ``"topk"``'s SAM re-masking (``ovmap.embed.remask.load_point_masker``); None = the
            box of the visible pixels.
        frame_batch: frames projected together by ``"topk"`` (and its cut window).
        preprocess_workers: threads that preprocess (resize, normalise) the next batches' crops
            while the model encodes the current one; 0 = one after the other in this thread.
            Preprocessing costs about 2.4 ms a crop on one core, so with a GPU, whose model
            takes far less, use 4–8. Features do not depend on it.

    Instances without any crop (no best view, or nothing visible) get an all-zero feature:
    their similarity to every query is 0.
    """

    @checked("embed")
    def __init__(
        self,
        encoder: ClipEncoder,
        views: EmbedViews = "best",
        crop: Crop = "mask_box",
        top_k: AtLeastOne = 5,
        levels: AtLeastOne | None = None,
        expand: float = 0.1,
        batch_size: AtLeastOne = 64,
        min_points: int = 5,
        depth_tolerance: Metres | None = DEPTH_TOLERANCE,
        vis_threshold: Annotated[float, Range(ge=0, what="metres")] = VIS_THRESHOLD,
        sam: PointPromptMasker | None = None,
        frame_batch: AtLeastOne = 8,
        preprocess_workers: Count = 0,
    ):
        if levels is None:
            levels = 1 if views == "best" else 3  # topk: OpenMask3D's; masks: CROP_SCALES
        self.encoder = encoder
        self.views = views
        self.crop = crop
        self.top_k = top_k
        self.levels = levels
        self.expand = expand
        self.batch_size = batch_size
        self.min_points = min_points
        self.depth_tolerance = depth_tolerance
        self.vis_threshold = vis_threshold
        self.sam = sam
        self.frame_batch = frame_batch
        self.preprocess_workers = preprocess_workers

    def crops(
        self, imap: InstanceMap, scene: Scene, segmenter: Segmenter | None = None
    ) -> ViewCrops:
        """The crops the stage embeds (M of them), each shrunk by the encoder as it is cut.

        ``segmenter`` (the one that made the map) gives the best frames' 2D masks to
        ``crop="mask_box"`` / ``"mask_box_masked"`` and the representative masks to
        ``views="masks"``; it is prepared for ``scene`` here.
        """
        kw = dict(levels=self.levels, expand=self.expand, shrink=self.encoder.shrink)
        source = self.encoder.crop_source(scene)
        if source is not scene:
            if segmenter is not None:
                segmenter.prepare(scene)
                segmenter = _RealFrames(segmenter, source.frames)
            scene = source
        if self.views == "masks":
            representative_masks(imap)  # a map without them fails before any work
            if segmenter is None:
                raise InputError(
                    "embed.views=masks cuts each object's representative 2D masks and needs the "
                    "segmenter that made the map: call the stage as stage(imap, scene, segmenter)"
                )
            segmenter.prepare(scene)
            return mask_view_crops(imap, scene.frames, segmenter, **kw)
        if self.views == "topk":
            return topk_view_crops(
                imap,
                scene.frames,
                k=self.top_k,
                vis_threshold=self.vis_threshold,
                batch_size=self.frame_batch,
                masker=self.sam,
                **kw,
            )
        if imap.num_instances and bool((imap.best_view < 0).all()):
            masks = REPRESENTATIVE_MASKS in (imap.provenance or {})
            log.warning(
                "embed: map %r records no instance's best view (a map of pipeline=sam3d or "
                "maskclustering, say): every feature is zero with embed.views=best; "
                "embed.views=topk finds the views from the instances' points%s",
                imap.scene_name,
                ", embed.views=masks from its objects' representative masks (MaskClustering's)"
                if masks
                else "",
            )
        if segmenter is not None and self.crop != "points":
            segmenter.prepare(scene)
        return best_view_crops(
            imap,
            scene.frames,
            min_points=self.min_points,
            depth_tolerance=self.depth_tolerance,
            crop=self.crop,
            segmenter=segmenter,
            **kw,
        )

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
            pending: deque[list[Future[Tensor]]] = deque()
            for chunk in chunks:
                pending.append([pool.submit(self.encoder.preprocess, c) for c in chunk])
                if len(pending) > 2:
                    yield torch.stack([f.result() for f in pending.popleft()])
            while pending:
                yield torch.stack([f.result() for f in pending.popleft()])

    @torch.no_grad()
    def __call__(
        self, imap: InstanceMap, scene: Scene, segmenter: Segmenter | None = None
    ) -> Tensor:
        """Features of the map's K instances.

        Args:
            imap: the map; ``views="best"`` reads ``imap.best_view`` / ``best_label`` (each
                instance's eq. 5 winner, -1 = none), ``"topk"`` its points and instances,
                ``"masks"`` its provenance's representative masks.
            scene: the scene the map was made of (its frames are cropped).
            segmenter: the 2D mask source that made ``imap``; used by the mask crops of
                ``views="best"`` and by ``views="masks"`` (their frames are segmented again,
                once each).

        Returns:
            (K, C) float32 L2-normalised features, on the CPU; zero rows for instances
            without a crop.
        """
        vc = self.crops(imap, scene, segmenter)
        feats = torch.nn.functional.normalize(self.encode_crops(vc.crops), dim=-1)
        k = imap.num_instances
        # views="masks": every listed mask gives exactly `levels` crops (mask_view_crops), so
        # this sum is levels · n_masks times the release's mean over masks of each mask's mean
        # crop feature, and normalising drops that factor: its object feature's direction.
        summed = scatter_sum(feats, vc.instance, k)
        out = torch.nn.functional.normalize(summed, dim=-1)  # zero rows stay zero
        missing = k - int(torch.unique(vc.instance).numel())
        if missing:
            log.info("embed: %d of %d instances have no visible crop (zero feature)", missing, k)
        return out


class _RealFrames:
    """A segmenter prepared for a scene, called on the scene's own frame of a crop frame (the
    crops of ``ClipEncoder.crop_source``'s scene are cut around the real frames' masks)."""

    def __init__(self, segmenter: Segmenter, frames):
        self.segmenter = segmenter
        self.frames = frames

    def prepare(self, scene: Scene) -> None:  # prepared for the real scene already
        pass

    def __call__(self, frame):
        return self.segmenter(self.frames.real_frame(frame))
