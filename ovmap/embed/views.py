"""Which views of each instance to embed, and the image crops cut from them.

Two view policies (DESIGN.md, "CLIP"):

- the paper's: each instance's best-scoring view (``InstanceMap.best_view``, score
  α·pixels + β·points chosen upstream) → ``best_view_crops``;
- the released code's (OpenMask3D's extractor): the top-k frames by visible projected points →
  ``topk_views`` then ``view_crops``.

A point is *visible* in a frame when it projects inside the colour image in front of the camera
and, with a depth test, is not behind the frame's depth by more than ``depth_tol`` metres (pixels
with depth 0 = invalid never occlude). The depth test projects with the depth intrinsics ``K``,
so it works whatever the colour resolution. Crops are OpenMask3D's multi-level boxes: the
bounding box of the visible projected points, expanded on each side by ``int(side · expand) · l``
for level l = 0..levels−1 and clipped to the image. Frame indices are positions in ``frames``.
"""

from __future__ import annotations

from collections.abc import Sequence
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
        crops: M (h, w, 3) uint8 colour crops.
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


def _visibility(points: Tensor, frames: Sequence[Frame], depth_tol: float | None):
    """(B, M) visibility and (B, M, 2) rounded colour pixels of ``points`` in B frames.

    Frames must share colour and depth sizes (they are projected in one batch).
    """
    hc, wc = frames[0].rgb.shape[:2]
    pts = points.to(torch.float64)
    poses = torch.stack([f.cam_to_world for f in frames]).to(torch.float64)
    color = project_to_cameras(pts, torch.stack([f.color_K for f in frames]), poses)
    px = torch.round(color.uv).to(torch.int64)  # (B, M, 2)
    vis = (
        (color.z > 0)
        & (px[..., 0] >= 0)
        & (px[..., 0] < wc)
        & (px[..., 1] >= 0)
        & (px[..., 1] < hc)
    )
    if depth_tol is not None:
        h, w = frames[0].depth.shape
        dproj = project_to_cameras(pts, torch.stack([f.K for f in frames]), poses)
        dpx = torch.round(dproj.uv).to(torch.int64)
        inside = (
            (dproj.z > 0)
            & (dpx[..., 0] >= 0)
            & (dpx[..., 0] < w)
            & (dpx[..., 1] >= 0)
            & (dpx[..., 1] < h)
        )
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


def topk_views(
    imap: InstanceMap,
    frames: Sequence[Frame],
    k: int = 5,
    batch_size: int = 8,
    depth_tol: float | None = DEPTH_TOL,
) -> Tensor:
    """The k frames seeing most of each instance's points (OpenMask3D's view selection).

    Every frame is read once; all instance points are projected into ``batch_size`` frames at a
    time and visible points counted per (instance, frame) with one bincount.

    Returns:
        (K, k) int64 frame indices, best first (ties → lower frame index); -1 where fewer than k
        frames see the instance at all.
    """
    if k < 1:
        raise InputError(f"k must be >= 1; got {k}")
    t = _check(imap, frames)
    kk = imap.num_instances
    keep = imap.point_instance >= 0
    pts, ids = imap.points[keep], imap.point_instance[keep]
    counts = torch.zeros((kk, t), dtype=torch.int64)
    for start in range(0, t, batch_size):
        idx = list(range(start, min(start + batch_size, t)))
        loaded = [frames[i] for i in idx]
        # Frames of one batch are projected together when their image sizes agree.
        groups: dict[tuple, list[int]] = {}
        for j, f in enumerate(loaded):
            groups.setdefault((tuple(f.rgb.shape), tuple(f.depth.shape)), []).append(j)
        for js in groups.values():
            vis, _ = _visibility(pts, [loaded[j] for j in js], depth_tol)  # (B, M)
            b = len(js)
            bins = torch.arange(b).unsqueeze(1) * kk + ids.unsqueeze(0)  # (B, M)
            c = torch.bincount(bins[vis], minlength=b * kk).reshape(b, kk)
            counts[:, [idx[j] for j in js]] = c.T
    order = torch.sort(counts, dim=1, descending=True, stable=True).indices[:, :k]
    seen = torch.gather(counts, 1, order) > 0
    out = torch.where(seen, order, torch.full_like(order, -1))
    if out.shape[1] < k:
        out = torch.cat([out, out.new_full((kk, k - out.shape[1]), -1)], dim=1)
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
        hc, wc = frame.rgb.shape[:2]
        for j, i in enumerate(insts):
            if int(cnt[j]) < min_points:
                continue
            bx0, bx1, by0, by1 = int(x0[j]), int(x1[j]) + 1, int(y0[j]), int(y1[j]) + 1
            for lev in range(levels):
                ex = int((bx1 - bx0) * expand) * lev
                ey = int((by1 - by0) * expand) * lev
                box = (max(0, bx0 - ex), max(0, by0 - ey), min(wc, bx1 + ex), min(hc, by1 + ey))
                crops.append(frame.rgb[box[1] : box[3], box[0] : box[2]].clone())
                inst_out.append(i)
                frame_out.append(f)
                level_out.append(lev)
                boxes.append(box)
    return ViewCrops(
        crops=crops,
        instance=torch.tensor(inst_out, dtype=torch.int64),
        frame=torch.tensor(frame_out, dtype=torch.int64),
        level=torch.tensor(level_out, dtype=torch.int64),
        boxes=torch.tensor(boxes, dtype=torch.int64).reshape(-1, 4),
    )


def best_view_crops(
    imap: InstanceMap,
    frames: Sequence[Frame],
    instance_ids: Tensor | None = None,
    levels: int = 1,
    expand: float = 0.1,
    min_points: int = 5,
    depth_tol: float | None = DEPTH_TOL,
) -> ViewCrops:
    """Crops of each instance in its best view (``imap.best_view``; -1 = no crop), the paper's
    policy. Arguments as ``view_crops``; instances with fewer than ``min_points`` visible points
    in their best view give no crop."""
    if instance_ids is None:
        instance_ids = torch.arange(imap.num_instances, dtype=torch.int64)
    instance_ids = torch.as_tensor(instance_ids, dtype=torch.int64).reshape(-1)
    views = imap.best_view[instance_ids].unsqueeze(1)
    return view_crops(imap, frames, views, instance_ids, levels, expand, min_points, depth_tol)
