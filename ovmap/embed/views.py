"""Which views of each instance to embed, and the image crops cut from them.

Two view policies (DESIGN.md, "CLIP"):

- the paper's (Sec. III-C): each instance's best-scoring view (``InstanceMap.best_view``, score
  α·pixels + β·points chosen upstream), cropped to "the g mask area" → ``best_view_crops``.
  ``crop="mask_box"`` cuts the box of the best 2D mask (``best_label`` in that frame's masks,
  colour grid; the paper's reading), ``"mask_box_masked"`` the same box with the pixels outside
  the mask set to black (0, 0, 0), ``"points"`` the box of the instance's visible projected
  points (the rule before ``best_label`` existed). An instance without a best mask
  (``best_label`` −1) is cropped by its points' box.
- the released code's (OpenMask3D's ``FeaturesExtractor``, used by OV-MAP's release):
  ``topk_view_crops``, described below.
- MaskClustering's (``semantics/get_open-voc_features.py`` of PKU-EPIC/MaskClustering):
  ``mask_view_crops``, each object's representative 2D masks (a map of
  ``pipeline=maskclustering`` lists them in its provenance), described at the function.

Frame indices are positions in ``frames``. Multi-level crops are OpenMask3D's
(``mask2box_multi_level``): a box expanded on each side by ``int(side · expand) · l`` for level
l = 0..levels−1 and clipped to the image.

**The released extractor** (``topk_views``, ``topk_view_crops``). Every instance's points are
projected into every frame's *depth* image with its intrinsics, pixel coordinates truncated to
int (as the release does). A point is visible when it lies in front of the camera, inside the
image, on a valid depth pixel, and ``|depth − z| <= vis_threshold`` (two-sided; the released
config's 0.3 m, OpenMask3D's own 0.2 m). Per (frame, instance) the *distinct* pixels hit by
visible points are counted; each instance takes the ``k`` frames with most pixels (ties → the
lower frame index), frames with none excluded. In each chosen view the pixel set is mapped onto
the colour image (each depth pixel's footprint: the colour pixels that ``resample_labels``
would give it), SAM is prompted from it when a ``masker`` is given (``ovmap.embed.remask``) and
its mask's box is cropped; without SAM (or when SAM gives no mask) the box of the footprint of
the visible pixels is cropped. Departures from the release, each for a reason:

- an invalid depth pixel (0) sees nothing; the release compares with 0 and so counts points
  within ``vis_threshold`` of the camera plane as visible on holes;
- a point must lie in front of the camera (z > 0); the release projects any z ≠ 0;
- ties in the ranking go to the lower frame index (the release's argsort is unstable);
- SAM prompts and crops are placed on the colour image through the depth→colour pixel mapping;
  the release feeds depth-grid coordinates to SAM on the full colour image, which misplaces them
  when colour and depth differ in size (ScanNet: 1296×968 vs 640×480);
- a depth pixel whose footprint on the colour grid is empty (colour coarser than depth) gives
  neither a prompt nor box extent.

Crops are copied out of their frame as they are cut and, given ``shrink`` (the encoder's
``ClipEncoder.shrink``), reduced at once to what the model needs, so the crops held before
encoding cost at most about the model input's size each, not a piece of a 1296×968 frame.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from ovmap.data.types import Frame, Masks2D
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.camera import project_to_cameras
from ovmap.ops.image import resample_labels
from ovmap.ops.scatter import scatter_max, scatter_min
from ovmap.utils.params import choices

log = logging.getLogger(__name__)

DEPTH_TOLERANCE = 0.25  # one-sided occlusion tolerance of the point boxes (metres)
VIS_THRESHOLD = 0.3  # the released extractor's two-sided test (OV-MAP's config; OpenMask3D: 0.2)
Crop = Literal["mask_box", "mask_box_masked", "points"]
CROPS = choices(Crop)


class ViewCrops(NamedTuple):
    """M crops of instances in frames.

    Attributes:
        crops: M (h, w, 3) uint8 colour crops (as cut, or as ``shrink`` left them).
        instance: (M,) int64 instance of each crop.
        frame: (M,) int64 frame index (position in ``frames``) of each crop.
        level: (M,) int64 expansion level of each crop.
        boxes: (M, 4) int64 ``(x0, y0, x1, y1)`` colour-pixel box, x1/y1 exclusive.
        mask: (M,) int64 2D mask id (in its frame's segmenter labels) each crop was cut
            around, for ``mask_view_crops``; None for the other policies.
    """

    crops: list[Tensor]
    instance: Tensor
    frame: Tensor
    level: Tensor
    boxes: Tensor
    mask: Tensor | None = None


# --------------------------------------------------------------------------------------------
# The released extractor's visibility: distinct depth pixels of visible points.


class VisiblePixels(NamedTuple):
    """The distinct depth pixels hit by visible instance points in B frames, packed.

    Attributes:
        frame: (P,) int64 position of each entry's frame in the batch.
        instance: (P,) int64 instance of each entry.
        pixel: (P,) int64 flat depth pixel ``v · W + u``.
        counts: (B, K) int64 distinct visible pixels of each instance in each frame.

    Entries are unique and sorted by (frame, instance, pixel).
    """

    frame: Tensor
    instance: Tensor
    pixel: Tensor
    counts: Tensor


def visible_pixels(
    points: Tensor,
    point_instance: Tensor,
    num_instances: int,
    depth: Tensor,
    K: Tensor,
    cam_to_world: Tensor,
    vis_threshold: float = VIS_THRESHOLD,
) -> VisiblePixels:
    """The distinct pixels of each instance's visible points in each frame (OpenMask3D's
    ``visible_points_in_view_in_mask``, packed instead of a dense (B, K, H, W) array).

    Pixel coordinates are truncated to int, as the release does. A point is visible when
    z > 0, its pixel lies in the image, the pixel's depth d is valid (> 0) and
    ``|d − z| <= vis_threshold``.

    Args:
        points: (N, 3) world points, metres.
        point_instance: (N,) int64 instance of each point, 0..K−1.
        num_instances: K.
        depth: (B, H, W) float32 metres, 0 = invalid.
        K: (B, 3, 3) or (3, 3) intrinsics of ``depth``.
        cam_to_world: (B, 4, 4) camera-to-world poses, OpenCV axes.
        vis_threshold: metres.

    Returns:
        ``VisiblePixels`` on ``points``' device.

    Example:
        >>> K = torch.tensor([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]])
        >>> pts = torch.tensor([[0.0, 0, 2], [0.1, 0, 2], [0.0, 0, 3]])  # the last is occluded
        >>> vp = visible_pixels(pts, torch.tensor([0, 0, 1]), 2, torch.full((1, 4, 4), 2.0),
        ...                     K, torch.eye(4)[None])
        >>> vp.pixel.tolist(), vp.counts.tolist()  # both points of 0 hit pixel (1, 1)
        ([5], [[1, 0]])
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3); got {tuple(points.shape)}")
    if point_instance.shape != points.shape[:1]:
        raise InputError(
            f"point_instance must be ({points.shape[0]},); got {tuple(point_instance.shape)}"
        )
    if depth.ndim != 3:
        raise InputError(f"depth must be (B, H, W); got {tuple(depth.shape)}")
    if cam_to_world.shape != (depth.shape[0], 4, 4):
        raise InputError(
            f"cam_to_world must be ({depth.shape[0]}, 4, 4); got {tuple(cam_to_world.shape)}"
        )
    b, h, w = depth.shape
    kk, n = int(num_instances), points.shape[0]
    proj = project_to_cameras(points.double(), K.double(), cam_to_world.double())
    # Clamped first so that a point near the camera plane cannot overflow int64.
    px = torch.trunc(proj.uv.clamp(-2.0, 2.0**40)).long()  # (B, N, 2)
    u, v = px[..., 0], px[..., 1]
    inside = (proj.z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)  # (B, N)
    flat = v.clamp(0, h - 1) * w + u.clamp(0, w - 1)  # (B, N)
    d = torch.gather(depth.reshape(b, -1).double(), 1, flat)  # (B, N)
    vis = inside & (d > 0) & ((d - proj.z).abs() <= vis_threshold)
    row = torch.arange(b, device=points.device).unsqueeze(1).expand(b, n)
    bins = row[vis] * kk + point_instance.unsqueeze(0).expand(b, n)[vis]  # (V,)
    key = torch.unique(bins * (h * w) + flat[vis])  # sorted (frame, instance, pixel)
    pair = key // (h * w)
    counts = torch.bincount(pair, minlength=b * kk).reshape(b, kk)
    return VisiblePixels(pair // kk, pair % kk, key % (h * w), counts)


def _frame_pixels(
    imap: InstanceMap, frames: Sequence[Frame], batch_size: int, vis_threshold: float
) -> Iterator[tuple[int, Frame, Tensor, Tensor, Tensor]]:
    """Per frame, in index order and read once: ``(index, frame, counts (K,), offsets (K+1,),
    pixels (P,))``; instance i's distinct visible pixels are ``pixels[offsets[i]:offsets[i+1]]``
    (sorted). Frames of a batch that share a depth size are projected together."""
    kk = imap.num_instances
    keep = imap.point_instance >= 0
    pts, ids = imap.points[keep], imap.point_instance[keep]
    for start in range(0, len(frames), batch_size):
        loaded = [frames[i] for i in range(start, min(start + batch_size, len(frames)))]
        groups: dict[tuple, list[int]] = {}
        for j, f in enumerate(loaded):
            groups.setdefault(tuple(f.depth.shape), []).append(j)
        stats: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
        for js in groups.values():
            vp = visible_pixels(
                pts,
                ids,
                kk,
                torch.stack([loaded[j].depth for j in js]),
                torch.stack([loaded[j].K for j in js]),
                torch.stack([loaded[j].cam_to_world for j in js]),
                vis_threshold,
            )
            ends = torch.searchsorted(vp.frame, torch.arange(len(js) + 1), right=False)
            for r, j in enumerate(js):
                offsets = torch.zeros(kk + 1, dtype=torch.int64)
                offsets[1:] = torch.cumsum(vp.counts[r], 0)
                stats[j] = vp.counts[r], offsets, vp.pixel[ends[r] : ends[r + 1]]
        for j, frame in enumerate(loaded):
            yield start + j, frame, *stats[j]


def pixel_footprints(frame: Frame) -> Tensor:
    """(H·W, 4) int64 box ``(x0, y0, x1, y1)`` (x1/y1 exclusive) on the colour grid of each
    depth pixel's footprint: the colour pixels that take it when the depth grid is resampled
    onto the colour grid (``resample_labels``, pixel-centre aligned, through the intrinsics).
    An empty footprint is ``(Wc, Hc, 0, 0)``, so that it drops out of min/max reductions.

    Example:
        >>> f = Frame(torch.zeros(4, 4, 3, dtype=torch.uint8), torch.ones(2, 2),
        ...           torch.tensor([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]]), torch.eye(4), 0,
        ...           rgb_K=torch.tensor([[2.0, 0, 1.5], [0, 2.0, 1.5], [0, 0, 1]]))
        >>> pixel_footprints(f).tolist()  # each depth pixel covers 2×2 colour pixels
        [[0, 0, 2, 2], [2, 0, 4, 2], [0, 2, 2, 4], [2, 2, 4, 4]]
    """
    h, w = frame.image_size
    hc, wc = frame.rgb.shape[:2]
    if frame.rgb_K is None:  # one grid: each pixel is its own footprint
        flat = torch.arange(h * w)
        u, v = flat % w, flat // w
        return torch.stack([u, v, u + 1, v + 1], dim=1)
    ids = torch.arange(1, h * w + 1, dtype=torch.int64).reshape(h, w)
    src = resample_labels(ids, (hc, wc), frame.K, frame.rgb_K).reshape(-1) - 1  # (Hc·Wc,)
    cu = torch.arange(wc).repeat(hc)
    cv = torch.arange(hc).repeat_interleave(wc)
    ok = src >= 0
    src, cu, cv = src[ok], cu[ok], cv[ok]
    return torch.stack(
        [
            scatter_min(cu, src, h * w, fill=wc)[0],
            scatter_min(cv, src, h * w, fill=hc)[0],
            scatter_max(cu, src, h * w, fill=-1)[0] + 1,
            scatter_max(cv, src, h * w, fill=-1)[0] + 1,
        ],
        dim=1,
    )


def _footprints_of(frame: Frame, cache: dict) -> Tensor:
    """``pixel_footprints(frame)``, computed once per camera geometry."""
    key = (
        tuple(frame.depth.shape),
        tuple(frame.rgb.shape),
        tuple(frame.K.flatten().tolist()),
        None if frame.rgb_K is None else tuple(frame.rgb_K.flatten().tolist()),
    )
    if key not in cache:
        cache[key] = pixel_footprints(frame)
    return cache[key]


def mask_box(mask: Tensor) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` box (x1/y1 exclusive) of a (H, W) bool mask; None when empty
    (OpenMask3D's ``mask2box``).

    Example:
        >>> m = torch.zeros(4, 5, dtype=torch.bool); m[1:3, 2] = True
        >>> mask_box(m)
        (2, 1, 3, 3)
    """
    cols = torch.nonzero(mask.any(dim=0)).squeeze(1)
    if cols.numel() == 0:
        return None
    rows = torch.nonzero(mask.any(dim=1)).squeeze(1)
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def topk_views(
    imap: InstanceMap,
    frames: Sequence[Frame],
    k: int = 5,
    batch_size: int = 8,
    vis_threshold: float = VIS_THRESHOLD,
) -> Tensor:
    """The k frames in which each instance's visible points hit most distinct depth pixels
    (the released extractor's view selection; see the module docstring). Every frame is read
    once.

    Returns:
        (K, k) int64 frame indices, best first (ties → lower frame index); -1 where fewer than k
        frames see the instance at all.
    """
    if k < 1:
        raise InputError(f"k must be >= 1; got {k}")
    t = _check(imap, frames)
    counts = torch.zeros((imap.num_instances, t), dtype=torch.int64)
    for i, _, cnt, _, _ in _frame_pixels(imap, frames, batch_size, vis_threshold):
        counts[:, i] = cnt
    order = torch.sort(counts, dim=1, descending=True, stable=True).indices[:, :k]
    seen = torch.gather(counts, 1, order) > 0
    out = torch.where(seen, order, torch.full_like(order, -1))
    if out.shape[1] < k:
        out = torch.cat([out, out.new_full((out.shape[0], k - out.shape[1]), -1)], dim=1)
    return out


def topk_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    k: int = 5,
    levels: int = 3,
    expand: float = 0.1,
    vis_threshold: float = VIS_THRESHOLD,
    batch_size: int = 8,
    shrink: Callable[[Tensor], Tensor] | None = None,
    masker: Callable | None = None,
) -> ViewCrops:
    """The released extractor's crops: per instance its ``topk_views``, each cut around SAM's
    mask from the view's visible pixels (``masker``, a ``PointPromptMasker``) or, without one,
    around the visible pixels' footprint on the colour grid; ``levels`` boxes per view.

    Frames stream in index order and are read once; each instance keeps its running top-k views
    (most distinct pixels first, ties to the earlier frame). A view is cut (SAM, crops) once its
    frame is ``batch_size`` frames old, if it is still among the top k then: a view pushed out by
    a better one within that window costs nothing; one pushed out later was cut for nothing but
    is dropped (a view that leaves the top k never returns, so every final view was cut). At most
    K·k·levels crops, about ``2·batch_size`` frames and their views' pixel sets are held. SAM
    embeds each frame once for all of its views to cut.

    Args:
        imap: the instance map (points and point_instance are used).
        frames: the scene's frames (lazy).
        k: views per instance (OpenMask3D: 5).
        levels: crop levels per view (OpenMask3D: 3).
        expand: expansion ratio per level (OpenMask3D: 0.1).
        vis_threshold: the two-sided depth test, metres (released config 0.3, OpenMask3D 0.2).
        batch_size: frames projected together, and the cut window.
        shrink: applied to each crop as it is cut (``ClipEncoder.shrink``); None = keep it.
        masker: ``masker(rgb, prompts, keys)`` → one (Hc, Wc) bool mask or None per view
            (``ovmap.embed.remask.PointPromptMasker``); None = the pixels' box.

    Returns:
        ``ViewCrops`` ordered by frame, instance, level.
    """
    if k < 1:
        raise InputError(f"k must be >= 1; got {k}")
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    _check(imap, frames)
    kk = imap.num_instances
    # Per instance, its top views so far as [count, frame, crops], best first; crops None = not
    # cut yet (its frame is in the window).
    best: list[list[list]] = [[] for _ in range(kk)]
    kth = torch.zeros(kk, dtype=torch.int64)  # count a new view must beat (0 until k are held)
    # Frames of the last batch_size with views still to cut: index → (frame, [(instance, pixels)]).
    window: dict[int, tuple[Frame, list[tuple[int, Tensor]]]] = {}
    footprint_cache: dict = {}
    no_mask = [0]

    def cut(f: int) -> None:
        frame, views = window.pop(f)
        kept = {i: view for i, _ in views for view in best[i] if view[1] == f}
        views = [(i, pix) for i, pix in views if i in kept]
        if not views:
            return
        fp = _footprints_of(frame, footprint_cache)
        boxes, prompts = [], []
        for _, pix in views:
            own = fp[pix]  # (P, 4)
            own = own[own[:, 2] > own[:, 0]]
            boxes.append(
                None
                if own.numel() == 0
                else (
                    int(own[:, 0].min()),
                    int(own[:, 1].min()),
                    int(own[:, 2].max()),
                    int(own[:, 3].max()),
                )
            )
            # Each pixel prompts at its footprint's centre (itself when the grids are one).
            centre = torch.stack([own[:, 0] + own[:, 2] - 1, own[:, 1] + own[:, 3] - 1], 1)
            prompts.append(centre.double() / 2)  # (P, 2) (x, y)
        if masker is not None:
            masks = masker(frame.rgb, prompts, [(f, i) for i, _ in views])
            for r, mask in enumerate(masks):
                box = None if mask is None else mask_box(mask)
                if box is None:
                    no_mask[0] += boxes[r] is not None
                else:
                    boxes[r] = box
        for (i, _), box in zip(views, boxes):
            kept[i][2] = [] if box is None else _level_crops(frame.rgb, box, levels, expand, shrink)

    for f, frame, cnt, offsets, pixels in _frame_pixels(imap, frames, batch_size, vis_threshold):
        # Frames come in index order, so an equal count never displaces a kept (earlier) view.
        for i in torch.nonzero(cnt > kth).squeeze(1).tolist():
            c = int(cnt[i])
            pix = pixels[offsets[i] : offsets[i + 1]].clone()
            window.setdefault(f, (frame, []))[1].append((i, pix))
            views = best[i]
            at = next((p for p, (cv, _, _) in enumerate(views) if cv < c), len(views))
            views.insert(at, [c, f, None])
            del views[k:]
            if len(views) == k:
                kth[i] = views[-1][0]
        for g in [g for g in window if g <= f - batch_size]:
            cut(g)
    for f in sorted(window):
        cut(f)
    if no_mask[0]:
        log.info("embed: SAM gave no mask in %d views: their visible pixels' box", no_mask[0])
    entries = sorted(
        (f, i, lev, b, crop)
        for i, views in enumerate(best)
        for _, f, crops in views
        for lev, b, crop in crops
    )
    return _view_crops(
        [e[4] for e in entries],
        [e[1] for e in entries],
        [e[0] for e in entries],
        [e[2] for e in entries],
        [e[3] for e in entries],
    )


# --------------------------------------------------------------------------------------------
# Point boxes (the best view's ``crop="points"`` and its fallback).


def _in_image(px: Tensor, z: Tensor, height: int, width: int) -> Tensor:
    """Whether rounded pixels (..., 2) of points at depth ``z`` (...) lie in front, in the image."""
    u, v = px[..., 0], px[..., 1]
    return (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def _visibility(points: Tensor, frames: Sequence[Frame], depth_tolerance: float | None):
    """(B, M) visibility and (B, M, 2) rounded colour pixels of ``points`` in B frames.

    A point is visible when it projects inside the colour image in front of the camera and, with
    a depth test, is not behind the frame's depth by more than ``depth_tolerance`` metres (pixels with
    depth 0 = invalid never occlude). The depth test projects with the depth intrinsics ``K``.
    Frames must share colour and depth sizes (they are projected in one batch).
    """
    hc, wc = frames[0].rgb.shape[:2]
    pts = points.to(torch.float64)
    poses = torch.stack([f.cam_to_world for f in frames]).to(torch.float64)
    color = project_to_cameras(pts, torch.stack([f.color_K for f in frames]), poses)
    px = torch.round(color.uv).to(torch.int64)  # (B, M, 2)
    vis = _in_image(px, color.z, hc, wc)
    if depth_tolerance is not None:
        h, w = frames[0].depth.shape
        dproj = project_to_cameras(pts, torch.stack([f.K for f in frames]), poses)
        dpx = torch.round(dproj.uv).to(torch.int64)
        inside = _in_image(dpx, dproj.z, h, w)
        flat = dpx[..., 1].clamp(0, h - 1) * w + dpx[..., 0].clamp(0, w - 1)
        depth = torch.stack([f.depth for f in frames]).reshape(len(frames), -1)
        d = torch.gather(depth, 1, flat).to(torch.float64)
        vis &= ~(inside & (d > 0) & (dproj.z > d + depth_tolerance))
    return vis, px


def _check(imap: InstanceMap, frames: Sequence[Frame]) -> int:
    t = len(frames)
    if t == 0:
        raise InputError("no frames to take views from")
    return t


class _Segments(NamedTuple):
    """Points sorted by instance: instance i's are ``order[offsets[i]:offsets[i + 1]]``."""

    order: Tensor
    offsets: Tensor


def _segments(imap: InstanceMap) -> _Segments:
    pid = imap.point_instance
    order = torch.argsort(pid, stable=True)
    order = order[pid[order] >= 0]
    offsets = torch.zeros(imap.num_instances + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(imap.instance_sizes(), 0)
    return _Segments(order, offsets)


def _point_boxes(
    imap: InstanceMap,
    segs: _Segments,
    frame: Frame,
    insts: list[int],
    depth_tolerance: float | None,
) -> tuple[Tensor, list[tuple[int, int, int, int]]]:
    """Visible point counts (n,) of instances ``insts`` in ``frame`` and their colour boxes."""
    parts = [segs.order[segs.offsets[i] : segs.offsets[i + 1]] for i in insts]
    sel = torch.cat(parts)
    local = torch.repeat_interleave(
        torch.arange(len(insts)), torch.tensor([len(s) for s in parts], dtype=torch.int64)
    )
    vis, px = _visibility(imap.points[sel], [frame], depth_tolerance)
    vis, px = vis[0], px[0]
    lv, u, v = local[vis], px[vis, 0], px[vis, 1]
    n = len(insts)
    cnt = torch.bincount(lv, minlength=n)
    x0, _ = scatter_min(u, lv, n, fill=0)
    x1, _ = scatter_max(u, lv, n, fill=0)
    y0, _ = scatter_min(v, lv, n, fill=0)
    y1, _ = scatter_max(v, lv, n, fill=0)
    boxes = [(int(x0[j]), int(y0[j]), int(x1[j]) + 1, int(y1[j]) + 1) for j in range(n)]
    return cnt, boxes


def view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    views: Tensor,
    instance_ids: Tensor | None = None,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tolerance: float | None = DEPTH_TOLERANCE,
    shrink: Callable[[Tensor], Tensor] | None = None,
) -> ViewCrops:
    """Multi-level crops around instances' visible projected points in given views (the colour
    box of the points that project inside the colour image, in front, not occluded by more than
    ``depth_tolerance``); each needed frame is read once.

    Args:
        imap: the instance map (points and point_instance are used).
        frames: the scene's frames (lazy).
        views: (K', V) int64 frame indices per instance, -1 = none.
        instance_ids: (K',) int64 instances the rows of ``views`` belong to; None = 0..K−1.
        levels: crop levels per view (OpenMask3D: 3).
        expand: expansion ratio per level (OpenMask3D: 0.1).
        min_points: views where fewer instance points are visible give no crop.
        depth_tolerance: occlusion tolerance in metres; None = no depth test.
        shrink: applied to each crop as it is cut (``ClipEncoder.shrink``); None = keep it.

    Returns:
        ``ViewCrops`` ordered by frame, then instance, then level.
    """
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    instance_ids, views = _rows(imap, frames, views, instance_ids)
    segs = _segments(imap)
    rows, cols = torch.nonzero(views >= 0, as_tuple=True)
    pair_inst, pair_frame = instance_ids[rows], views[rows, cols]
    out = _Collector()
    for f in torch.unique(pair_frame).tolist():
        insts = torch.unique(pair_inst[pair_frame == f]).tolist()
        frame = frames[f]
        cnt, boxes = _point_boxes(imap, segs, frame, insts, depth_tolerance)
        for j, i in enumerate(insts):
            if int(cnt[j]) >= min_points:
                out.add(i, f, _level_crops(frame.rgb, boxes[j], levels, expand, shrink))
    return out.done()


def _rows(imap, frames, views, instance_ids) -> tuple[Tensor, Tensor]:
    if instance_ids is None:
        instance_ids = torch.arange(imap.num_instances, dtype=torch.int64)
    instance_ids = torch.as_tensor(instance_ids, dtype=torch.int64).reshape(-1)
    views = torch.as_tensor(views, dtype=torch.int64).reshape(instance_ids.shape[0], -1)
    t = _check(imap, frames)
    if (views >= t).any():
        raise InputError(f"view indices must be < {t} frames; got {int(views.max())}")
    return instance_ids, views


class _Collector:
    """Gathers (instance, frame, level crops) into a ``ViewCrops``."""

    def __init__(self):
        self.crops, self.instance, self.frame, self.level, self.boxes = [], [], [], [], []

    def add(self, i: int, f: int, level_crops) -> None:
        for lev, b, crop in level_crops:
            self.crops.append(crop)
            self.instance.append(i)
            self.frame.append(f)
            self.level.append(lev)
            self.boxes.append(b)

    def done(self) -> ViewCrops:
        return _view_crops(self.crops, self.instance, self.frame, self.level, self.boxes)


# --------------------------------------------------------------------------------------------
# The paper's best view.


def label_boxes(labels: Tensor, num_labels: int) -> Tensor:
    """(M + 1, 4) int64 box ``(x0, y0, x1, y1)`` (x1/y1 exclusive) of each id 0..M of a label
    image; an absent id gets ``(W, H, 0, 0)`` (x1 <= x0).

    Args:
        labels: (H, W) integer label image, 0 = none, 1..M.
        num_labels: M.

    Example:
        >>> lab = torch.tensor([[0, 1, 1], [2, 0, 1]])
        >>> label_boxes(lab, 3)[1:].tolist()
        [[1, 0, 3, 2], [0, 1, 1, 2], [3, 2, 0, 0]]
    """
    if labels.ndim != 2:
        raise InputError(f"labels must be (H, W); got {tuple(labels.shape)}")
    h, w = labels.shape
    ids = labels.reshape(-1).long()
    keep = (ids >= 0) & (ids <= num_labels)
    cu = torch.arange(w, device=labels.device).repeat(h)[keep]
    cv = torch.arange(h, device=labels.device).repeat_interleave(w)[keep]
    ids, m = ids[keep], num_labels + 1
    return torch.stack(
        [
            scatter_min(cu, ids, m, fill=w)[0],
            scatter_min(cv, ids, m, fill=h)[0],
            scatter_max(cu, ids, m, fill=-1)[0] + 1,
            scatter_max(cv, ids, m, fill=-1)[0] + 1,
        ],
        dim=1,
    )


def best_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    instance_ids: Tensor | None = None,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tolerance: float | None = DEPTH_TOLERANCE,
    shrink: Callable[[Tensor], Tensor] | None = None,
    crop: str = "points",
    segmenter: Callable[[Frame], Masks2D] | None = None,
) -> ViewCrops:
    """Crops of each instance in its best view (``imap.best_view``; -1 = no crop), the paper's
    policy; each best frame is read, and segmented, once.

    Args:
        crop: ``"mask_box"`` = the box of the best 2D mask (id ``imap.best_label`` in
            ``segmenter(frame)``, colour grid); ``"mask_box_masked"`` = that box with pixels
            outside the mask set to black (0, 0, 0); ``"points"`` = the box of the visible
            projected points (``view_crops``). Instances with ``best_label`` −1, or whose id is
            not among the frame's masks, take the points' box (counted in the log).
        segmenter: the frame → masks source that made the map (already prepared for the
            scene); needed by the mask crops when an instance has a best mask.
        The others as ``view_crops``; ``min_points`` applies to the points' boxes only.

    Returns:
        ``ViewCrops`` ordered by frame, then instance, then level.
    """
    if crop not in CROPS:
        raise InputError(f"crop must be one of {', '.join(CROPS)}; got {crop!r}")
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    if instance_ids is None:
        instance_ids = torch.arange(imap.num_instances, dtype=torch.int64)
    instance_ids = torch.as_tensor(instance_ids, dtype=torch.int64).reshape(-1)
    views = imap.best_view[instance_ids].unsqueeze(1)
    if crop == "points":
        return view_crops(
            imap, frames, views, instance_ids, levels, expand, min_points, depth_tolerance, shrink
        )
    instance_ids, views = _rows(imap, frames, views, instance_ids)
    seen = views[:, 0] >= 0
    inst, frame_of = instance_ids[seen], views[seen, 0]
    label_of = imap.best_label[inst]
    if segmenter is None and bool((label_of >= 1).any()):
        raise InputError(
            f"crop={crop!r} cuts the best 2D mask of each instance and needs the segmenter that "
            "made the map: call the stage as stage(imap, scene, segmenter), or use crop='points'"
        )
    segs = _segments(imap)
    out = _Collector()
    unlabelled = int((label_of < 1).sum())
    absent = 0
    for f in torch.unique(frame_of).tolist():
        here = frame_of == f
        insts, labels = inst[here].tolist(), label_of[here].tolist()
        frame = frames[f]
        points_box = [i for i, lab in zip(insts, labels) if lab < 1]
        mask_crops: dict[int, list] = {}
        if len(points_box) < len(insts):
            masks = segmenter(frame)
            m = masks.num_masks
            lab_img = masks.labels
            boxes = label_boxes(lab_img, m)  # (M + 1, 4)
            for i, lab in zip(insts, labels):
                if lab < 1:
                    continue
                b = boxes[lab].tolist() if lab <= m else [0, 0, 0, 0]
                if b[2] <= b[0]:
                    absent += 1
                    points_box.append(i)
                    continue
                keep = lab_img == lab if crop == "mask_box_masked" else None
                mask_crops[i] = _level_crops(frame.rgb, tuple(b), levels, expand, shrink, keep)
        if points_box:
            points_box.sort()
            cnt, pboxes = _point_boxes(imap, segs, frame, points_box, depth_tolerance)
            for j, i in enumerate(points_box):
                if int(cnt[j]) >= min_points:
                    mask_crops[i] = _level_crops(frame.rgb, pboxes[j], levels, expand, shrink)
        for i in sorted(mask_crops):
            out.add(i, f, mask_crops[i])
    if unlabelled:
        log.info(
            "embed: %d of %d instances have no best 2D mask (best_label -1): cropped by their "
            "visible points' box",
            unlabelled,
            len(inst),
        )
    if absent:
        log.warning(
            "embed: the best 2D mask of %d instances is not among their frame's masks (is the "
            "segmenter the one that made the map?): cropped by their visible points' box",
            absent,
        )
    return out.done()


# --------------------------------------------------------------------------------------------
# MaskClustering's representative masks.

REPRESENTATIVE_MASKS = "representative_masks"
"""The provenance key under which a ``pipeline=maskclustering`` map lists each object's masks."""


def representative_masks(imap: InstanceMap) -> list[list[tuple[int, int]]]:
    """Each instance's representative 2D masks as ``(frame index, mask id)``, from the map's
    provenance (``[frame index, mask id, coverage]`` per mask, as ``MaskClusteringPipeline``
    records them: the object's masks of highest coverage, the release's ``repre_mask_list``).

    Raises:
        InputError: the map lists no representative masks (it was not made by
            ``pipeline=maskclustering``), or not one list per instance.
    """
    reps = (imap.provenance or {}).get(REPRESENTATIVE_MASKS)
    if reps is None:
        made_by = (imap.provenance or {}).get("pipeline", "unknown")
        raise InputError(
            "embed.views=masks needs a map of pipeline=maskclustering (experiment="
            "baseline_maskclustering), whose provenance lists each object's representative 2D "
            f"masks; map {imap.scene_name!r} has none (pipeline={made_by}): use embed.views=best "
            "or embed.views=topk"
        )
    if not isinstance(reps, list) or len(reps) != imap.num_instances:
        got = len(reps) if isinstance(reps, list) else type(reps).__name__
        raise InputError(
            f"map {imap.scene_name!r}: provenance[{REPRESENTATIVE_MASKS!r}] must hold one list "
            f"per instance ({imap.num_instances}); got {got}"
        )
    out = []
    for i, masks in enumerate(reps):
        try:
            out.append([(int(m[0]), int(m[1])) for m in masks])
        except (TypeError, ValueError, IndexError):
            raise InputError(
                f"map {imap.scene_name!r}: instance {i}'s representative masks must be "
                f"[frame index, mask id, coverage] lists; got {masks!r}"
            ) from None
    return out


def white_square(crop: Tensor) -> Tensor:
    """``crop`` (h, w, 3) pasted on a white (255) square of side max(h, w), at column offset
    (side − w) // 2 and row offset (side − h) // 2 (MaskClustering's ``pad_into_square``). An
    empty crop (0 × 0) gives one white pixel (the release cannot preprocess it).

    Example:
        >>> white_square(torch.zeros(1, 3, 3, dtype=torch.uint8))[..., 0].tolist()
        [[255, 255, 255], [0, 0, 0], [255, 255, 255]]
    """
    h, w = crop.shape[:2]
    side = max(h, w, 1)
    out = torch.full((side, side, crop.shape[2]), 255, dtype=crop.dtype)
    top, left = (side - h) // 2, (side - w) // 2
    out[top : top + h, left : left + w] = crop
    return out


def mask_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    segmenter: Callable[[Frame], Masks2D],
    levels: int = 3,
    expand: float = 0.1,
    shrink: Callable[[Tensor], Tensor] | None = None,
) -> ViewCrops:
    """MaskClustering's crops (``semantics/get_open-voc_features.py``): for each instance, each
    of its representative 2D masks (``representative_masks``), cut at ``levels`` levels out of
    its frame's full colour image.

    Per mask (id ``m`` of frame ``f``): the mask is ``segmenter(frames[f]).labels == m`` on the
    colour grid (labels of another size are first resized as OpenCV's nearest, as the release
    resizes its mask to the RGB image); top/bottom are its least and greatest row, left/right
    its least and greatest column. Level l's box expands each side by ``int((right − left) ·
    expand) · l`` columns and ``int((bottom − top) · expand) · l`` rows, clipped to the image,
    and the crop is ``rgb[top:bottom, left:right]``: half-open, so at level 0 the mask's last
    row and column are left out, as in the release (``boxes`` holds these bounds, x1/y1
    exclusive). The background is kept (not blanked). Each crop is pasted on a white square
    (``white_square``) and then given to ``shrink``.

    Each listed mask gives exactly ``levels`` crops (a box of a non-empty mask always exists,
    even when a one-row or one-column mask makes the crop itself empty: it is then all white).
    So the stage's feature — the renormalised sum of the crops' normalised features — is the
    release's: the sum over masks of ``levels`` times each mask's mean crop feature is
    ``levels`` · (number of masks) times the mean over masks of the mask features, and the
    scale is lost in the normalisation, leaving the direction of the release's unnormalised
    object feature (its ``softmax(100 · sim)`` argmax ranks classes by the same cosine).
    A mask whose id covers no pixel of its frame (not the segmenter that made the map) gives
    no crop and is left out of its instance's mean, with a warning; the release would fail.

    Args:
        imap: a map of ``pipeline=maskclustering`` (its provenance is read).
        frames: the scene's frames (lazy); the masks' frame indices are positions in it.
        segmenter: the 2D mask source that made the map, prepared for the scene.
        levels: crops per mask (the release's ``CROP_SCALES``: 3).
        expand: expansion ratio per level (the release's 0.1).
        shrink: applied to each padded crop as it is cut (``ClipEncoder.shrink``).

    Returns:
        ``ViewCrops`` ordered by frame, then instance, then the mask's place in the instance's
        list, then level, with ``mask`` set. Each needed frame is read and segmented once; a
        mask listed by several instances is cut once and its crops shared.
    """
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    reps = representative_masks(imap)
    t = len(frames)
    entries = sorted((f, i, j, m) for i, masks in enumerate(reps) for j, (f, m) in enumerate(masks))
    bad = [f for f, _, _, _ in entries if not 0 <= f < t]
    if bad:
        raise InputError(
            f"map {imap.scene_name!r}: representative masks name frame {bad[0]}, but the scene "
            f"has {t} frames (is it the scene, with the frame stride, that made the map?)"
        )
    crops, inst, frame_of, level, boxes, mask_of = [], [], [], [], [], []
    absent = 0
    pad = white_square if shrink is None else (lambda c: shrink(white_square(c)))
    for f, group in itertools.groupby(entries, key=lambda e: e[0]):
        here = list(group)
        frame = frames[f]
        labels = segmenter(frame).labels.cpu()
        size = tuple(frame.rgb.shape[:2])
        if tuple(labels.shape) != size:
            from ovmap.stages.maskclustering import released_nearest_resize

            labels = released_nearest_resize(labels, size)
        top = max(m for _, _, _, m in here)
        lab_boxes = label_boxes(labels, max(top, 0))
        cut: dict[int, list] = {}
        for _, i, _, m in here:
            if m not in cut:
                b = lab_boxes[m].tolist() if 1 <= m <= top else [0, 0, 0, 0]
                if b[2] <= b[0]:
                    cut[m] = []
                else:  # the release's box: right/bottom = the greatest column/row itself
                    box = (b[0], b[1], b[2] - 1, b[3] - 1)
                    cut[m] = _level_crops(frame.rgb, box, levels, expand, pad)
            if not cut[m]:
                absent += 1
            for lev, bx, crop in cut[m]:
                crops.append(crop)
                inst.append(i)
                frame_of.append(f)
                level.append(lev)
                boxes.append(bx)
                mask_of.append(m)
    if absent:
        log.warning(
            "embed: %d of %d representative masks cover no pixel of their frame's masks (is "
            "the segmenter the one that made the map?): left out of their objects' features",
            absent,
            len(entries),
        )
    return _view_crops(crops, inst, frame_of, level, boxes)._replace(
        mask=torch.tensor(mask_of, dtype=torch.int64)
    )


# --------------------------------------------------------------------------------------------
# Crops.


def _level_crops(
    rgb: Tensor,
    box: tuple[int, int, int, int],
    levels: int,
    expand: float,
    shrink: Callable[[Tensor], Tensor] | None = None,
    keep: Tensor | None = None,
):
    """(level, box, crop) of OpenMask3D's multi-level crops around ``box`` (x0, y0, x1, y1);
    each crop is a copy (not a view holding the frame), its pixels outside ``keep`` ((Hc, Wc)
    bool, None = all kept) set to black, then passed through ``shrink`` if given."""
    hc, wc = rgb.shape[:2]
    bx0, by0, bx1, by1 = box
    out = []
    for lev in range(levels):
        ex = int((bx1 - bx0) * expand) * lev
        ey = int((by1 - by0) * expand) * lev
        b = (max(0, bx0 - ex), max(0, by0 - ey), min(wc, bx1 + ex), min(hc, by1 + ey))
        crop = rgb[b[1] : b[3], b[0] : b[2]]
        if keep is not None:
            crop = crop * keep[b[1] : b[3], b[0] : b[2], None].to(crop.dtype)  # a new tensor
        elif shrink is None:
            crop = crop.clone()
        out.append((lev, b, crop if shrink is None else _own(shrink(crop), rgb)))
    return out


def _own(crop: Tensor, rgb: Tensor) -> Tensor:
    """``crop`` itself, or a copy when it still shares ``rgb``'s storage (keeping it alive)."""
    if crop.untyped_storage().data_ptr() == rgb.untyped_storage().data_ptr():
        return crop.clone()
    return crop


def _view_crops(crops, instance, frame, level, boxes) -> ViewCrops:
    return ViewCrops(
        crops=crops,
        instance=torch.tensor(instance, dtype=torch.int64),
        frame=torch.tensor(frame, dtype=torch.int64),
        level=torch.tensor(level, dtype=torch.int64),
        boxes=torch.tensor(boxes, dtype=torch.int64).reshape(-1, 4),
    )
