"""CPU kernels of the projection lift (``ovmap.ops.lift``): label histograms and the visibility
test, one frame per call in numba.

They do what the tensor ops of ``lift_masks_by_projection`` and ``_pack`` do, in one pass over
a frame's points or pixels instead of a dozen whole-(B, N) tensors: ``torch.bincount`` over a
batch of label images alone cost ~4 ms a 640×480 frame on two CPU cores, the loop below ~0.1 ms.
Points are projected in float64 (the torch path: float32), so the two attach the same points
but for those within a rounding of a pixel boundary (a few in ten thousand).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def label_histogram(labels, num_labels):
    """(B, num_labels) int64 pixel count of every label in each of B label images.

    Args:
        labels: (B, P) int32 flattened label images, values in [0, num_labels).
        num_labels: the number of bins.
    """
    out = np.zeros((labels.shape[0], num_labels), np.int64)
    for b in range(labels.shape[0]):
        row, hist = labels[b], out[b]
        for p in range(row.shape[0]):
            hist[row[p]] += 1
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def attach_visible(
    points, R, t, fx, fy, cx, cy, depth, labels, h, w, tolerance, point_out, label_out
):
    """The points of one frame that land on a valid depth pixel within ``tolerance`` of their
    own depth and under a mask, in rising point order.

    Args:
        points: (N, 3) float32 world points.
        R: (3, 3) float64 camera-to-world rotation; t: (3,) float64 camera centre.
        fx, fy, cx, cy: float64 intrinsics of the depth / label grid.
        depth: (H·W,) float32 depth image, 0 = invalid.
        labels: (H·W,) int32 mask labels, 0 = none.
        h, w: the image size.
        tolerance: float32 metres.
        point_out, label_out: (N,) int64, filled from the front.

    Returns:
        How many points were attached (the filled length of the outputs).
    """
    zs = np.empty(1, np.float32)
    k = 0
    for i in range(points.shape[0]):
        dx, dy, dz = points[i, 0] - t[0], points[i, 1] - t[1], points[i, 2] - t[2]
        z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if not z > 0:
            continue
        u = np.rint(fx * (R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz) / z + cx)
        v = np.rint(fy * (R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz) / z + cy)
        if not (u >= 0 and u < w and v >= 0 and v < h):
            continue
        pix = int(v) * w + int(u)
        d = depth[pix]
        lab = labels[pix]
        zs[0] = z
        if d > 0 and abs(d - zs[0]) <= tolerance and lab > 0:
            point_out[k] = i
            label_out[k] = lab
            k += 1
    return k
