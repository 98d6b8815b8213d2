"""Which views of each instance to embed, and the image crops cut from them.

Two view policies (DESIGN.md, "CLIP"):

- the paper's: each instance's best-scoring view (``InstanceMap.best_view``, score
  α·pixels + β·points chosen upstream) → ``best_view_crops``;
- the released code's (OpenMask3D's extractor): the top-k frames by visible projected points →
  ``topk_view_crops`` (one pass over the frames; ``topk_views`` then ``view_crops`` is the same
  in two passes).

A point is *visible* in a frame when it projects inside the colour image in front of the camera
and, with a depth test, is not behind the frame's depth by more than ``depth_tol`` metres (pixels
with depth 0 = invalid never occlude). The depth test projects with the depth intrinsics ``K``,
so it works whatever the colour resolution. Crops are OpenMask3D's multi-level boxes: the
bounding box of the visible projected points, expanded on each side by ``int(side · expand) · l``
for level l = 0..levels−1 and clipped to the image. Frame indices are positions in ``frames``.

Crops are copied out of their frame as they are cut and, given ``shrink`` (the encoder's
``ClipEncoder.shrink``), reduced at once to what the model needs, so the crops held before
encoding cost at most about the model input's size each, not a piece of a 1296×968 frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ovmap.data.types import Frame
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.ops.camera import project_to_cameras
from ovmap.ops.scatter import scatter_max, scatter_min

DEPTH_TOL = 0.25  # OpenMask3D's visibility threshold (metres)


class ViewCrops(NamedTuple):
    """M crops of instances in frames.

    Attributes:
        crops: M (h, w, 3) uint8 colour crops (as cut, or as ``shrink`` left them).
        instance: (M,) int64 instance of each crop.
        frame: (M,) int64 frame index (position in ``frames``) of each crop.
        level: (M,) int64 expansion level of each crop.
        boxes: (M, 4) int64 ``(x0, y0, x1, y1)`` colour-pixel box, x1/y1 exclusive.
    """

    crops: list[Tensor]
    instance: Tensor
    frame: Tensor
    level: Tensor
    boxes: Tensor


def _in_image(px: Tensor, z: Tensor, height: int, width: int) -> Tensor:
    """Whether rounded pixels (..., 2) of points at depth ``z`` (...) lie in front, in the image."""
    u, v = px[..., 0], px[..., 1]
    return (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)


def _visibility(points: Tensor, frames: Sequence[Frame], depth_tol: float | None):
    """(B, M) visibility and (B, M, 2) rounded colour pixels of ``points`` in B frames.

    Frames must share colour and depth sizes (they are projected in one batch).
    """
    hc, wc = frames[0].rgb.shape[:2]
    pts = points.to(torch.float64)
    poses = torch.stack([f.cam_to_world for f in frames]).to(torch.float64)
    color = project_to_cameras(pts, torch.stack([f.color_K for f in frames]), poses)
    px = torch.round(color.uv).to(torch.int64)  # (B, M, 2)
    vis = _in_image(px, color.z, hc, wc)
    if depth_tol is not None:
        h, w = frames[0].depth.shape
        dproj = project_to_cameras(pts, torch.stack([f.K for f in frames]), poses)
        dpx = torch.round(dproj.uv).to(torch.int64)
        inside = _in_image(dpx, dproj.z, h, w)
        flat = dpx[..., 1].clamp(0, h - 1) * w + dpx[..., 0].clamp(0, w - 1)
        depth = torch.stack([f.depth for f in frames]).reshape(len(frames), -1)
        d = torch.gather(depth, 1, flat).to(torch.float64)
        vis &= ~(inside & (d > 0) & (dproj.z > d + depth_tol))
    return vis, px


def _check(imap: InstanceMap, frames: Sequence[Frame]) -> int:
    t = len(frames)
    if t == 0:
        raise InputError("no frames to take views from")
    return t


def _frame_visibility(
    imap: InstanceMap,
    frames: Sequence[Frame],
    batch_size: int,
    depth_tol: float | None,
    boxes: bool,
) -> Iterator[tuple[int, Frame, Tensor, Tensor | None]]:
    """Per frame, in index order and read once: ``(index, frame, counts (K,), boxes (K, 4))``.

    ``counts`` are each instance's visible points; ``boxes`` (when asked for) the
    ``(x0, y0, x1, y1)`` colour-pixel box of those points, x1/y1 exclusive (0 where none).
    All instance points are projected into ``batch_size`` frames at a time (frames of a batch
    that share image sizes in one projection) and counted with one bincount.
    """
    kk = imap.num_instances
    keep = imap.point_instance >= 0
    pts, ids = imap.points[keep], imap.point_instance[keep]
    for start in range(0, len(frames), batch_size):
        loaded = [frames[i] for i in range(start, min(start + batch_size, len(frames)))]
        groups: dict[tuple, list[int]] = {}
        for j, f in enumerate(loaded):
            groups.setdefault((tuple(f.rgb.shape), tuple(f.depth.shape)), []).append(j)
        stats: dict[int, tuple[Tensor, Tensor | None]] = {}
        for js in groups.values():
            vis, px = _visibility(pts, [loaded[j] for j in js], depth_tol)  # (B, M)
            b = len(js)
            bins = (torch.arange(b).unsqueeze(1) * kk + ids.unsqueeze(0))[vis]  # (V,)
            cnt = torch.bincount(bins, minlength=b * kk).reshape(b, kk)
            box = None
            if boxes:
                u, v = px[..., 0][vis], px[..., 1][vis]
                box = torch.stack(
                    [
                        scatter_min(u, bins, b * kk, fill=0)[0],
                        scatter_min(v, bins, b * kk, fill=0)[0],
                        scatter_max(u, bins, b * kk, fill=-1)[0] + 1,
                        scatter_max(v, bins, b * kk, fill=-1)[0] + 1,
                    ],
                    dim=1,
                ).reshape(b, kk, 4)
            for r, j in enumerate(js):
                stats[j] = cnt[r], None if box is None else box[r]
        for j, frame in enumerate(loaded):
            yield start + j, frame, *stats[j]


def topk_views(
    imap: InstanceMap,
    frames: Sequence[Frame],
    k: int = 5,
    batch_size: int = 8,
    depth_tol: float | None = DEPTH_TOL,
) -> Tensor:
    """The k frames seeing most of each instance's points (OpenMask3D's view selection).

    Every frame is read once (``_frame_visibility``).

    Returns:
        (K, k) int64 frame indices, best first (ties → lower frame index); -1 where fewer than k
        frames see the instance at all.
    """
    if k < 1:
        raise InputError(f"k must be >= 1; got {k}")
    t = _check(imap, frames)
    counts = torch.zeros((imap.num_instances, t), dtype=torch.int64)
    for i, _, cnt, _ in _frame_visibility(imap, frames, batch_size, depth_tol, boxes=False):
        counts[:, i] = cnt
    order = torch.sort(counts, dim=1, descending=True, stable=True).indices[:, :k]
    seen = torch.gather(counts, 1, order) > 0
    out = torch.where(seen, order, torch.full_like(order, -1))
    if out.shape[1] < k:
        out = torch.cat([out, out.new_full((out.shape[0], k - out.shape[1]), -1)], dim=1)
    return out


def view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    views: Tensor,
    instance_ids: Tensor | None = None,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tol: float | None = DEPTH_TOL,
    shrink: Callable[[Tensor], Tensor] | None = None,
) -> ViewCrops:
    """Multi-level crops of instances in given views; each needed frame is read once.

    Args:
        imap: the instance map (points and point_instance are used).
        frames: the scene's frames (lazy).
        views: (K', V) int64 frame indices per instance, -1 = none.
        instance_ids: (K',) int64 instances the rows of ``views`` belong to; None = 0..K−1.
        levels: crop levels per view (OpenMask3D: 3).
        expand: expansion ratio per level (OpenMask3D: 0.1).
        min_points: views where fewer instance points are visible give no crop.
        depth_tol: occlusion tolerance in metres; None = no depth test.
        shrink: applied to each crop as it is cut (``ClipEncoder.shrink``); None = keep it.

    Returns:
        ``ViewCrops`` ordered by frame, then instance, then level.
    """
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    if instance_ids is None:
        instance_ids = torch.arange(imap.num_instances, dtype=torch.int64)
    instance_ids = torch.as_tensor(instance_ids, dtype=torch.int64).reshape(-1)
    views = torch.as_tensor(views, dtype=torch.int64).reshape(instance_ids.shape[0], -1)
    t = _check(imap, frames)
    if (views >= t).any():
        raise InputError(f"view indices must be < {t} frames; got {int(views.max())}")
    # Points sorted by instance: segment i is order[offsets[i]:offsets[i + 1]].
    pid = imap.point_instance
    order = torch.argsort(pid, stable=True)
    order = order[pid[order] >= 0]
    offsets = torch.zeros(imap.num_instances + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(imap.instance_sizes(), 0)
    rows, cols = torch.nonzero(views >= 0, as_tuple=True)
    pair_inst, pair_frame = instance_ids[rows], views[rows, cols]
    crops, inst_out, frame_out, level_out, boxes = [], [], [], [], []
    for f in torch.unique(pair_frame).tolist():
        insts = torch.unique(pair_inst[pair_frame == f]).tolist()
        segs = [order[offsets[i] : offsets[i + 1]] for i in insts]
        sel = torch.cat(segs)
        local = torch.repeat_interleave(
            torch.arange(len(insts)), torch.tensor([len(s) for s in segs])
        )
        frame = frames[f]
        vis, px = _visibility(imap.points[sel], [frame], depth_tol)
        vis, px = vis[0], px[0]
        lv, u, v = local[vis], px[vis, 0], px[vis, 1]
        n = len(insts)
        cnt = torch.bincount(lv, minlength=n)
        x0, _ = scatter_min(u, lv, n, fill=0)
        x1, _ = scatter_max(u, lv, n, fill=0)
        y0, _ = scatter_min(v, lv, n, fill=0)
        y1, _ = scatter_max(v, lv, n, fill=0)
        for j, i in enumerate(insts):
            if int(cnt[j]) < min_points:
                continue
            box = (int(x0[j]), int(y0[j]), int(x1[j]) + 1, int(y1[j]) + 1)
            for lev, b, crop in _level_crops(frame.rgb, box, levels, expand, shrink):
                crops.append(crop)
                inst_out.append(i)
                frame_out.append(f)
                level_out.append(lev)
                boxes.append(b)
    return _view_crops(crops, inst_out, frame_out, level_out, boxes)


def _level_crops(
    rgb: Tensor,
    box: tuple[int, int, int, int],
    levels: int,
    expand: float,
    shrink: Callable[[Tensor], Tensor] | None = None,
):
    """(level, box, crop) of OpenMask3D's multi-level crops around ``box`` (x0, y0, x1, y1);
    each crop is a copy (not a view holding the frame), passed through ``shrink`` if given."""
    hc, wc = rgb.shape[:2]
    bx0, by0, bx1, by1 = box
    out = []
    for lev in range(levels):
        ex = int((bx1 - bx0) * expand) * lev
        ey = int((by1 - by0) * expand) * lev
        b = (max(0, bx0 - ex), max(0, by0 - ey), min(wc, bx1 + ex), min(hc, by1 + ey))
        crop = rgb[b[1] : b[3], b[0] : b[2]]
        out.append((lev, b, crop.clone() if shrink is None else _own(shrink(crop), rgb)))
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


def topk_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    k: int = 5,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tol: float | None = DEPTH_TOL,
    batch_size: int = 8,
    shrink: Callable[[Tensor], Tensor] | None = None,
) -> ViewCrops:
    """``view_crops(imap, frames, topk_views(imap, frames, k))`` reading every frame once.

    Frames stream in index order; each instance keeps its running top-k views (most visible
    points first, ties to the earlier frame). A view's crops are cut once its frame is
    ``batch_size`` frames old, if the view is still among the top k then: a view pushed out by a
    better one within that window (common, as an object comes into sight over consecutive
    frames) costs no crop or ``shrink``. So at most K·k·levels crops and about ``2·batch_size``
    frames are ever held, and no frame is read twice (the two-step form reads each chosen frame
    again). ``shrink`` as in ``view_crops``.

    Returns:
        ``ViewCrops`` equal to the two-step form's, ordered by frame, instance, level.
    """
    if k < 1:
        raise InputError(f"k must be >= 1; got {k}")
    if levels < 1:
        raise InputError(f"levels must be >= 1; got {levels}")
    _check(imap, frames)
    kk = imap.num_instances
    # Per instance, its top views so far as [count, frame, crops], best first; crops None = not
    # cut yet (its frame is in the window), [] = too few points for a crop.
    best: list[list[list]] = [[] for _ in range(kk)]
    kth = torch.zeros(kk, dtype=torch.int64)  # count a new view must beat (0 until k are held)
    # Frames of the last batch_size with views still to cut: index → (frame, [(instance, box)]).
    window: dict[int, tuple[Frame, list[tuple[int, tuple]]]] = {}

    def cut(f: int) -> None:
        frame, views = window.pop(f)
        for i, box in views:
            for view in best[i]:
                if view[1] == f:  # still kept
                    view[2] = _level_crops(frame.rgb, box, levels, expand, shrink)

    for f, frame, cnt, box in _frame_visibility(imap, frames, batch_size, depth_tol, boxes=True):
        # Frames come in index order, so an equal count never displaces a kept (earlier) view.
        for i in torch.nonzero(cnt > kth).squeeze(1).tolist():
            c = int(cnt[i])
            if c >= min_points:
                window.setdefault(f, (frame, []))[1].append((i, tuple(box[i].tolist())))
            views = best[i]
            at = next((p for p, (cv, _, _) in enumerate(views) if cv < c), len(views))
            views.insert(at, [c, f, None if c >= min_points else []])
            del views[k:]
            if len(views) == k:
                kth[i] = views[-1][0]
        for g in [g for g in window if g <= f - batch_size]:
            cut(g)
    for f in sorted(window):
        cut(f)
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


def best_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    instance_ids: Tensor | None = None,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tol: float | None = DEPTH_TOL,
    shrink: Callable[[Tensor], Tensor] | None = None,
) -> ViewCrops:
    """Crops of each instance in its best view (``imap.best_view``; -1 = no crop), the paper's
    policy. Arguments as ``view_crops``; instances with fewer than ``min_points`` visible points
    in their best view give no crop."""
    if instance_ids is None:
        instance_ids = torch.arange(imap.num_instances, dtype=torch.int64)
    instance_ids = torch.as_tensor(instance_ids, dtype=torch.int64).reshape(-1)
    views = imap.best_view[instance_ids].unsqueeze(1)
    return view_crops(
        imap, frames, views, instance_ids, levels, expand, min_points, depth_tol, shrink
    )
