"""Label images moved between pixel grids (colour ↔ depth) by pixel-centre-aligned nearest sampling.

One op for every place a 2D mask meets another grid: the lift (colour masks → depth grid), the
simulated segmenter (depth-grid instance images → colour grid) and the crops. Pixel centres are
at integers (DESIGN.md); a target pixel takes the source pixel whose centre is nearest to the
target centre's position in the source image.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np
import torch
from torch import Tensor

from ovmap.errors import InputError


def resample_labels(
    labels: Tensor,
    size: tuple[int, int],
    K_src: Tensor | None = None,
    K_dst: Tensor | None = None,
) -> Tensor:
    """Nearest-samples a label image onto another grid, pixel centres aligned.

    Without intrinsics the two images are taken to cover the same field of view: target pixel
    (u, v) sits at ``((u + 0.5) · W_src / W - 0.5, (v + 0.5) · H_src / H - 0.5)`` in the source
    (torch's ``nearest-exact``, OpenCV's ``INTER_NEAREST_EXACT``). With both intrinsics (two
    cameras at one optical centre, as ScanNet's colour and depth share a pose) the target pixel
    centre goes through ``K_src · K_dst⁻¹``; target pixels that fall outside the source get 0.
    When ``K_src`` is ``s · K_dst`` with the pixel-centre convention the two modes agree.

    Args:
        labels: (H_src, W_src) or (B, H_src, W_src) integer label image(s), 0 = none.
        size: (H, W) of the target grid.
        K_src: (3, 3) or (B, 3, 3) intrinsics of ``labels``' grid.
        K_dst: (3, 3) or (B, 3, 3) intrinsics of the target grid.

    Returns:
        (H, W) or (B, H, W) labels of ``labels``' dtype on its device.

    Example:
        >>> lab = torch.tensor([[1, 2], [3, 4]])
        >>> resample_labels(lab, (4, 4)).tolist()[0], resample_labels(lab, (1, 1)).tolist()
        ([1, 1, 2, 2], [[4]])
    """
    if labels.ndim not in (2, 3):
        raise InputError(f"labels must be (H, W) or (B, H, W); got {tuple(labels.shape)}")
    if labels.dtype.is_floating_point or labels.dtype == torch.bool:
        raise InputError(f"labels must be an integer image; got {labels.dtype}")
    height, width = int(size[0]), int(size[1])
    if height < 1 or width < 1:
        raise InputError(f"target size must be positive; got {tuple(size)}")
    if (K_src is None) != (K_dst is None):
        raise InputError("give both K_src and K_dst, or neither")
    batched = labels.ndim == 3
    lab = labels if batched else labels.unsqueeze(0)  # (B, h, w)
    b, h, w = lab.shape
    device = lab.device
    if K_src is None:
        if (h, w) == (height, width):
            return labels.clone()
        rows = ((torch.arange(height, device=device) + 0.5) * h / height).long().clamp(max=h - 1)
        cols = ((torch.arange(width, device=device) + 0.5) * w / width).long().clamp(max=w - 1)
        out = lab[:, rows[:, None], cols[None, :]]
        return out if batched else out[0]
    ks = _batch_K(K_src, b, "K_src")
    kd = _batch_K(K_dst, b, "K_dst")
    warps = [_warp_index(ks[i], kd[i], (h, w), (height, width)) for i in range(b)]
    if device.type == "cpu":  # numpy: no intra-op threads (this runs in read-ahead threads too)
        src = lab.reshape(b, -1).numpy()
        out = np.zeros((b, height * width), dtype=src.dtype)
        for i, (flat, inside) in enumerate(warps):
            np.copyto(out[i], np.take(src[i], flat.numpy()), where=inside.numpy())
        out = torch.from_numpy(out).reshape(b, height, width)
        return out if batched else out[0]
    flat, inside = (torch.stack(x).to(device) for x in zip(*warps))  # (B, HW)
    out = torch.gather(lab.reshape(b, -1), 1, flat)
    out = torch.where(inside, out, torch.zeros_like(out)).reshape(b, height, width)
    return out if batched else out[0]


_WARPS: OrderedDict[tuple, tuple[Tensor, Tensor]] = OrderedDict()
_WARPS_KEPT = 8  # a scene has one or two (colour → depth, depth → colour)
_WARPS_LOCK = threading.Lock()


def _warp_index(
    K_src: Tensor, K_dst: Tensor, src_hw: tuple[int, int], dst_hw: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """(HW,) int64 flat source pixel of every target pixel and (HW,) bool whether it falls in
    the source, for one pair of intrinsics; the last few pairs are kept (every frame of a scene
    shares its pair), so a frame's resampling is one gather."""
    ks_key, kd_key = (tuple(k.double().flatten().tolist()) for k in (K_src, K_dst))
    key = (ks_key, kd_key, tuple(src_hw), tuple(dst_hw))
    with _WARPS_LOCK:
        hit = _WARPS.get(key)
        if hit is not None:
            _WARPS.move_to_end(key)
            return hit
    (h, w), (height, width) = src_hw, dst_hw
    ks, kd = K_src.cpu().to(torch.float64), K_dst.cpu().to(torch.float64)
    vv, uu = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    pix = torch.stack([uu, vv, torch.ones_like(uu)], dim=-1).reshape(-1, 3)  # (HW, 3)
    src = pix @ (ks @ torch.linalg.inv(kd)).T  # (HW, 3)
    su = torch.floor(src[:, 0] / src[:, 2] + 0.5).long()
    sv = torch.floor(src[:, 1] / src[:, 2] + 0.5).long()
    inside = (su >= 0) & (su < w) & (sv >= 0) & (sv < h)  # (HW,)
    flat = sv.clamp(0, h - 1) * w + su.clamp(0, w - 1)
    with _WARPS_LOCK:
        _WARPS[key] = (flat, inside)
        while len(_WARPS) > _WARPS_KEPT:
            _WARPS.popitem(last=False)
    return flat, inside


def _batch_K(K: Tensor, b: int, name: str) -> Tensor:
    if K.shape == (3, 3):
        return K.unsqueeze(0).expand(b, 3, 3)
    if K.shape != (b, 3, 3):
        raise InputError(f"{name} must be (3, 3) or ({b}, 3, 3); got {tuple(K.shape)}")
    return K
