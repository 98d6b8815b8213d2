"""What the fidelity scripts share: a released method's own code run on the CPU beside ovmap
(its CUDA-only and multi-process pieces replaced by exact CPU equivalents), the scene files both
read, and the comparisons they print.

Nothing of a release is copied here: the scripts import it from the user's clone
(``release_environment``); what stands in for its unavailable pieces is written from reading
them (``pointops``' kNN kernel, ``multiprocessing.Pool``, ``Tensor.cuda``), and a test checks the
kNN against a literal CPU port of the CUDA kernel (``knn_query_kernel``).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import multiprocessing
import sys
import types
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
import torch
from PIL import Image
from scipy.spatial import cKDTree
from torch import Tensor

ROOT = Path(__file__).resolve().parents[2]

RELEASE_MODULES = {  # module → what to pip install for it
    "cv2": "opencv-python-headless",
    "sklearn": "scikit-learn",
    "open3d": "open3d",
    "scipy": "scipy",
    "numba": "numba",
    "PIL": "pillow",
    "tqdm": "tqdm",
    "imageio": "imageio",
}
"""What the released OV-MAP / SAM3D modules import at their top and use (besides torch, numpy)."""

ONLY_IMPORTED = ("pandas", "matplotlib", "matplotlib.pyplot", "matplotlib.colors")
"""Modules the release's ``utils/util.py`` imports for plotting only; stubbed when absent."""


class FidelityError(RuntimeError):
    """A fidelity run cannot go on (a missing package, a clone that is not the release)."""


def tree_levels(leaves: list, merge: Callable) -> list[list]:
    """Every level of the pairwise frame tree, leaves first, as the releases build it: (2t, 2t+1)
    merged at each level, an odd last node passing up unchanged (``ovmap.ops.tree``'s streaming
    form gives the last level's one node; the releases' traces are compared level by level)."""
    levels = [list(leaves)]
    while len(levels[-1]) > 1:
        nodes = levels[-1]
        nxt = [merge(nodes[j], nodes[j + 1]) for j in range(0, len(nodes) - 1, 2)]
        levels.append(nxt + nodes[len(nodes) - len(nodes) % 2 :])
    return levels


def check_release_modules(extra: dict[str, str] | None = None) -> None:
    """Raises ``FidelityError`` naming what to ``pip install`` when a module the release
    needs is missing. Nothing is installed: the project's own environment stays as it is."""
    need = {**RELEASE_MODULES, **(extra or {})}
    missing = [pkg for mod, pkg in need.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise FidelityError(
            "the released code needs modules this Python lacks: "
            + ", ".join(missing)
            + ". Install them beside ovmap, e.g. into a folder of their own so the project's "
            "environment stays as it is:\n"
            f"    {sys.executable} -m pip install --no-deps --target /tmp/release-deps "
            + " ".join(missing)
            + (" threadpoolctl" if "scikit-learn" in missing else "")
            + "\n    PYTHONPATH=/tmp/release-deps <this command again>"
        )


# ------------------------------------------------------------------ pointops.knn_query on the CPU
@numba.njit(cache=True)
def _knn_kernel(nsample, xyz, new_xyz, start, end, idx, dist2):  # pragma: no cover - numba
    # One query per row, exactly as knn_query_cuda_kernel: a max-heap of nsample entries seeded
    # with (1e10, -1), a point replaces the root when its float32 d2 is strictly smaller, then
    # the heap is sorted ascending. float32 throughout (numba does not fuse multiply-adds).
    m = new_xyz.shape[0]
    for p in range(m):
        bd = np.full(nsample, np.float32(1e10), dtype=np.float32)
        bi = np.full(nsample, -1, dtype=np.int32)
        nx, ny, nz = new_xyz[p, 0], new_xyz[p, 1], new_xyz[p, 2]
        for i in range(start[p], end[p]):
            dx = nx - xyz[i, 0]
            dy = ny - xyz[i, 1]
            dz = nz - xyz[i, 2]
            d2 = np.float32(np.float32(dx * dx) + np.float32(dy * dy))
            d2 = np.float32(d2 + np.float32(dz * dz))
            if d2 < bd[0]:
                bd[0] = d2
                bi[0] = i
                _reheap(bd, bi, nsample)
        for k in range(nsample - 1, 0, -1):
            bd[0], bd[k] = bd[k], bd[0]
            bi[0], bi[k] = bi[k], bi[0]
            _reheap(bd, bi, k)
        idx[p, :] = bi
        dist2[p, :] = bd


@numba.njit(cache=True)
def _reheap(dist, idx, k):  # pragma: no cover - numba
    root = 0
    child = 1
    while child < k:
        if child + 1 < k and dist[child + 1] > dist[child]:
            child += 1
        if dist[root] > dist[child]:
            return
        dist[root], dist[child] = dist[child], dist[root]
        idx[root], idx[child] = idx[child], idx[root]
        root = child
        child = root * 2 + 1


def _batch_ranges(offset, new_offset, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(m,) start and end of the reference points each query searches (pointops' offsets:
    cumulative batch ends; a 0-d offset is one batch)."""
    off = np.atleast_1d(np.asarray(torch.as_tensor(offset).cpu(), dtype=np.int64))
    new_off = np.atleast_1d(np.asarray(torch.as_tensor(new_offset).cpu(), dtype=np.int64))
    batch = np.searchsorted(new_off, np.arange(m), side="right")  # get_bt_idx
    batch = np.minimum(batch, len(off) - 1)
    start = np.where(batch == 0, 0, off[np.maximum(batch - 1, 0)])
    return start.astype(np.int64), off[batch].astype(np.int64)


def knn_query_kernel(nsample, xyz, offset, new_xyz=None, new_offset=None):
    """A literal CPU port of pointops' ``knn_query_cuda_kernel`` (O(M·N)): the oracle.

    Same signature and result as ``knn_query``; use it on small inputs only.
    """
    if new_xyz is None or new_offset is None:
        new_xyz, new_offset = xyz, offset
    ref = np.ascontiguousarray(torch.as_tensor(xyz).detach().cpu().numpy(), dtype=np.float32)
    qry = np.ascontiguousarray(torch.as_tensor(new_xyz).detach().cpu().numpy(), dtype=np.float32)
    m = qry.shape[0]
    start, end = _batch_ranges(offset, new_offset, m)
    idx = np.zeros((m, nsample), np.int32)
    dist2 = np.zeros((m, nsample), np.float32)
    if m:
        _knn_kernel(int(nsample), ref, qry, start, end, idx, dist2)
    return torch.from_numpy(idx), _sqrt(dist2)


def _sqrt(d2: np.ndarray) -> Tensor:
    """``torch.sqrt`` of the kernel's float32 squared distances as CUDA computes it: correctly
    rounded (numpy's; torch's CPU float32 sqrt is off by one ulp for some values here)."""
    return torch.from_numpy(np.sqrt(d2.astype(np.float32)))


FUSED_D2 = False
"""``knn_query``'s squared distance as the kernel's source reads, unfused (False), or with the
two multiply-adds an nvcc build with its default ``--fmad=true`` may fuse them into
(``fma(dz, dz, fma(dy, dy, dx·dx))``, emulated in float64; True): a sensitivity check
(``--knn-fma``), as which contraction a compiled kernel holds can only be seen on a GPU."""


def _float32_d2(qry: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The kernel's float32 ``(dx·dx + dy·dy) + dz·dz`` of row-aligned points."""
    d = (qry - ref).astype(np.float32)
    if FUSED_D2:
        d = d.astype(np.float64)  # products of float32 are exact in float64
        t = (d[..., 0] * d[..., 0]).astype(np.float32).astype(np.float64)
        t = (d[..., 1] * d[..., 1] + t).astype(np.float32).astype(np.float64)
        return (d[..., 2] * d[..., 2] + t).astype(np.float32)
    sq = d * d
    return (sq[..., 0] + sq[..., 1]) + sq[..., 2]


def knn_query(nsample, xyz, offset, new_xyz=None, new_offset=None):
    """``pointops.knn_query`` (``libs/pointops/functions/query.py``) on the CPU, exactly.

    For each query point of ``new_xyz`` (all of ``xyz`` when None), the ``nsample`` nearest
    points of ``xyz`` in the same batch (pointops' offsets: cumulative batch sizes, a 0-d
    tensor for one batch), as the CUDA kernel finds them: squared distances in float32 without
    fused multiply-adds, a point replacing the current worst only when strictly nearer — so
    for ``nsample = 1`` the lowest index among equally near points — and ``(idx, sqrt(dist2))``
    (correctly rounded, as CUDA's ``sqrtf``) returned, idx -1 (and distance 1e5) where a batch has too few points.

    ``nsample = 1`` (all the release calls) runs on a KD-tree: every candidate whose float64
    distance is within 1e-6 relative of the nearest is rescored in the kernel's float32
    arithmetic (its rounding moves a squared distance by < 4e-7 relative, so no farther point
    can win), ties to the lowest index. Larger ``nsample`` uses the literal kernel port, whose
    heap decides the order of ties.

    Args:
        nsample: neighbours per query.
        xyz: (N, 3) float32 reference points.
        offset: (B,) or 0-d int batch ends of ``xyz``.
        new_xyz: (M, 3) float32 queries; None = ``xyz``.
        new_offset: (B,) or 0-d batch ends of ``new_xyz``.

    Returns:
        ``(idx (M, nsample) int32, dist (M, nsample) float32)``, as pointops returns them.
    """
    if nsample != 1:
        return knn_query_kernel(nsample, xyz, offset, new_xyz, new_offset)
    if new_xyz is None or new_offset is None:
        new_xyz, new_offset = xyz, offset
    ref = np.ascontiguousarray(torch.as_tensor(xyz).detach().cpu().numpy(), dtype=np.float32)
    qry = np.ascontiguousarray(torch.as_tensor(new_xyz).detach().cpu().numpy(), dtype=np.float32)
    m = qry.shape[0]
    start, end = _batch_ranges(offset, new_offset, m)
    idx = np.full(m, -1, np.int64)
    d2 = np.full(m, np.float32(1e10), np.float32)
    for s, e in {(int(a), int(b)) for a, b in zip(start, end)}:
        rows = np.nonzero((start == s) & (end == e))[0]
        if e <= s or rows.size == 0:
            continue
        idx[rows], d2[rows] = _nearest_float32(ref[s:e], qry[rows])
        idx[rows] += s
    found = d2 < np.float32(1e10)
    idx[~found] = -1
    d2[~found] = np.float32(1e10)
    return torch.from_numpy(idx.astype(np.int32)[:, None]), _sqrt(d2[:, None])


def _nearest_float32(ref: np.ndarray, qry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``ref`` row of each ``qry`` row as the kernel picks it (see ``knn_query``)."""
    tree = cKDTree(ref.astype(np.float64))
    q64 = qry.astype(np.float64)
    k = min(8, ref.shape[0])
    dist, nbr = tree.query(q64, k=k)
    dist, nbr = dist.reshape(len(qry), k), nbr.reshape(len(qry), k)
    bound = dist[:, :1] * (1 + 1e-6) + 1e-12
    out_i = np.empty(len(qry), np.int64)
    out_d = np.empty(len(qry), np.float32)
    near = dist <= bound  # (M, k) candidates that may win in float32
    full = near[:, -1] & (k < ref.shape[0])  # the k-th may not be the last candidate
    d2 = _float32_d2(qry[:, None, :], ref[nbr])  # (M, k)
    d2 = np.where(near, d2, np.float32(np.inf))
    best = d2.min(axis=1)
    pick = np.where(d2 == best[:, None], nbr, np.iinfo(np.int64).max).min(axis=1)
    out_i[:], out_d[:] = pick, best
    for r in np.nonzero(full)[0]:
        cand = np.array(tree.query_ball_point(q64[r], float(bound[r, 0])), dtype=np.int64)
        cd = _float32_d2(qry[r][None, :], ref[cand])
        low = cd.min()
        out_i[r], out_d[r] = cand[cd == low].min(), low
    return out_i, out_d


# ------------------------------------------------------------------ pytorch3d.ops.ball_query on the CPU
class BallQueryResult(NamedTuple):
    """What ``pytorch3d.ops.ball_query`` returns (its ``_KNN`` named tuple)."""

    dists: Tensor  # (N, P1, K) float32 squared distances, 0 where idx is -1
    idx: Tensor  # (N, P1, K) int64 neighbour indices into p2[n], -1 padded
    knn: Tensor | None  # (N, P1, K, D) the neighbours (0 where idx is -1); None unless return_nn


def _float32_sq_sum(diff: np.ndarray) -> np.ndarray:
    """``dist2 = 0; dist2 += diff[d] * diff[d]`` over the last axis in float32, in that order,
    as pytorch3d's ball-query kernels sum it (fused as ``fma`` when ``FUSED_D2``: see there)."""
    diff = np.asarray(diff, dtype=np.float32)
    out = np.zeros(diff.shape[:-1], np.float32)
    for d in range(diff.shape[-1]):
        x = diff[..., d]
        if FUSED_D2:  # fma(x, x, out): the float64 product of float32 values is exact
            out = (x.astype(np.float64) * x + out).astype(np.float32)
        else:
            out = (out + x * x).astype(np.float32)
    return out


def _ball_pairs(qry: np.ndarray, ref: np.ndarray, r2: np.float32) -> tuple[np.ndarray, ...]:
    """(i, j, d2) of every ``qry[i]``, ``ref[j]`` pair whose float32 squared distance is
    ``< r2``, ordered by i then j. Candidates come from a float64 KD-tree search with the
    radius widened by 1e-5 relative (a float32 sum of three squares is within ~4e-7 relative
    of the exact one, so no pair that passes in float32 is missed), then rescored."""
    bound = float(np.sqrt(np.float64(r2))) * (1.0 + 1e-5) + 1e-12
    pairs = cKDTree(qry.astype(np.float64)).sparse_distance_matrix(
        cKDTree(ref.astype(np.float64)), bound, output_type="ndarray"
    )
    i = pairs["i"].astype(np.int64)
    j = pairs["j"].astype(np.int64)
    d2 = _float32_sq_sum(qry[i] - ref[j])
    keep = d2 < r2
    i, j, d2 = i[keep], j[keep], d2[keep]
    order = np.lexsort((j, i))
    return i[order], j[order], d2[order]


def ball_query(
    p1,
    p2,
    lengths1=None,
    lengths2=None,
    K: int = 500,
    radius: float = 0.2,
    return_nn: bool = True,
) -> BallQueryResult:
    """``pytorch3d.ops.ball_query`` on the CPU, exactly as its kernels (CPU and CUDA alike)
    compute it: for each of the first ``lengths1[n]`` points of ``p1[n]``, the **first** ``K``
    of the first ``lengths2[n]`` points of ``p2[n]`` in index order (not the nearest) whose
    float32 squared distance (``0 + dx² + dy² + dz²`` summed in that order) is strictly below
    ``radius²`` (the float32 product of the float32 radius with itself); idx -1 and dists 0 in
    the unused slots.

    Args:
        p1: (N, P1, D) queries (zero padded; read as float32).
        p2: (N, P2, D) reference points (zero padded).
        lengths1: (N,) valid rows of ``p1`` per batch; None = P1 each.
        lengths2: (N,) valid rows of ``p2``; None = P2 each.
        K: neighbours kept per query.
        radius: the ball's radius.
        return_nn: also gather the neighbours' coordinates.

    Returns:
        ``BallQueryResult(dists, idx, knn)``, as pytorch3d returns ``_KNN``.

    Example:
        >>> q = torch.tensor([[[0.0, 0.0, 0.0]]])
        >>> r = torch.tensor([[[0.5, 0, 0], [0.01, 0, 0], [0.03, 0, 0], [0.0, 0.02, 0]]])
        >>> ball_query(q, r, K=20, radius=0.03, return_nn=False).idx[0, 0, :3].tolist()
        [1, 3, -1]
    """
    a = np.ascontiguousarray(torch.as_tensor(p1).detach().cpu().numpy(), dtype=np.float32)
    b = np.ascontiguousarray(torch.as_tensor(p2).detach().cpu().numpy(), dtype=np.float32)
    if a.shape[0] != b.shape[0]:
        raise ValueError("pts1 and pts2 must have the same batch dimension.")
    if a.shape[2] != b.shape[2]:
        raise ValueError("pts1 and pts2 must have the same point dimension.")
    n, p, dim = a.shape
    l1 = np.full(n, p, np.int64) if lengths1 is None else _as_int64(lengths1)
    l2 = np.full(n, b.shape[1], np.int64) if lengths2 is None else _as_int64(lengths2)
    r2 = np.float32(np.float32(radius) * np.float32(radius))
    idx = np.full((n, p, K), -1, np.int64)
    dists = np.zeros((n, p, K), np.float32)
    for k in range(n):
        qry, ref = a[k, : l1[k]], b[k, : l2[k]]
        if K <= 0 or len(qry) == 0 or len(ref) == 0:
            continue
        i, j, d2 = _ball_pairs(qry, ref, r2)
        first = np.searchsorted(i, i, side="left")  # each pair's query's first pair
        rank = np.arange(len(i)) - first
        keep = rank < K
        idx[k, i[keep], rank[keep]] = j[keep]
        dists[k, i[keep], rank[keep]] = d2[keep]
    knn = None
    if return_nn:  # the neighbours' coordinates, 0 in the unused slots
        gathered = np.zeros((n, p, K, dim), np.float32)
        for k in range(n):
            used = idx[k] >= 0
            gathered[k][used] = b[k][idx[k][used]]
        knn = torch.from_numpy(gathered)
    return BallQueryResult(torch.from_numpy(dists), torch.from_numpy(idx), knn)


def _as_int64(x) -> np.ndarray:
    return np.asarray(torch.as_tensor(x).detach().cpu().numpy(), dtype=np.int64).reshape(-1)


# ------------------------------------------------------------------ the release's environment
class SerialPool:
    """``multiprocessing.Pool`` run in this process, in order: ``imap`` / ``map`` give the
    results a pool gives (the release uses ``imap`` and keeps its order), the initializer
    runs once here."""

    def __init__(self, processes=None, initializer=None, initargs=(), *args, **kwargs):
        if initializer is not None:
            initializer(*initargs)

    def imap(self, fn: Callable, iterable: Iterable, chunksize: int = 1) -> Iterator:
        return (fn(x) for x in iterable)

    def map(self, fn: Callable, iterable: Iterable, chunksize=None) -> list:
        return [fn(x) for x in iterable]

    def __enter__(self) -> SerialPool:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def close(self) -> None:
        return None

    def join(self) -> None:
        return None


def _stub(name: str, **attrs) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    module.__fidelity_stub__ = True
    return module


def _not_available(what: str) -> Callable:
    def fail(*args, **kwargs):
        raise FidelityError(f"{what} is not available in a fidelity run (a stub)")

    return fail


class _NumpyArgsort(types.ModuleType):
    """numpy as a module attribute, with ``argsort`` replaced (only where it is installed)."""

    def __init__(self, argsort: Callable):
        super().__init__("numpy")
        self._argsort = argsort

    def __getattr__(self, name):
        return getattr(np, name)

    def argsort(self, a, axis=-1, kind=None, order=None, **kwargs):
        return self._argsort(a, axis=axis, kind=kind, order=order)


def stable_argsort(a, axis=-1, kind=None, order=None):
    """``np.argsort`` with equal keys in their original order (kind ``stable``)."""
    return np.argsort(a, axis=axis, kind="stable", order=order)


def random_tie_argsort(seed: int) -> Callable:
    """An ``np.argsort`` whose order among equal keys is drawn at random (seeded): what an
    unstable sort may pick, for the spread of the release's arbitrary voxel representative."""
    rng = np.random.default_rng(seed)

    def argsort(a, axis=-1, kind=None, order=None):
        a = np.asarray(a)
        if a.ndim != 1:
            return np.argsort(a, axis=axis, kind=kind, order=order)
        perm = rng.permutation(a.shape[0])
        return perm[np.argsort(a[perm], kind="stable")]

    return argsort


def release_stubs() -> dict[str, types.ModuleType]:
    """The stand-in modules a release imports: ``pointops`` (our exact CPU ``knn_query``) and
    ``segment_anything`` (only imported; calling it says it is not available)."""
    return {
        "pointops": _stub("pointops", knn_query=knn_query),
        "segment_anything": _stub(
            "segment_anything",
            build_sam=_not_available("segment_anything.build_sam"),
            SamAutomaticMaskGenerator=_not_available("segment_anything.SamAutomaticMaskGenerator"),
        ),
    }


def trusted_torch_load(original_load: Callable, trusted_dir: Path | None) -> Callable:
    """``torch.load`` that loads files under ``trusted_dir`` (the files this run wrote) with
    ``weights_only=False``, as the releases' torch did; every other file as ``original_load``."""

    def load(f, *args, **kwargs):
        if trusted_dir is not None and isinstance(f, str | Path):
            if Path(f).resolve().is_relative_to(Path(trusted_dir).resolve()):
                kwargs["weights_only"] = False
        return original_load(f, *args, **kwargs)

    return load


@contextlib.contextmanager
def release_environment(
    release: Path,
    argsort: Callable | None = stable_argsort,
    trusted_dir: Path | None = None,
    check: bool = True,
) -> Iterator[dict[str, types.ModuleType]]:
    """Imports the release's ``utils`` modules from the clone ``release`` with its unavailable
    pieces replaced, and undoes every replacement on exit.

    Replaced while inside: ``pointops`` (a stub module whose ``knn_query`` is ours, exact on the
    CPU), ``segment_anything`` (only imported), ``pandas`` / ``matplotlib`` when absent (only
    imported, for plots), ``torch.Tensor.cuda`` (returns the tensor: everything stays on the
    CPU), ``multiprocessing.Pool`` (``SerialPool``), ``torch.load`` of files under
    ``trusted_dir`` (the files this run wrote: loaded with ``weights_only=False``, as the
    release's torch did). With ``argsort`` the release's ``utils.util`` module (its ``Voxelize``)
    sorts with it in place of ``np.argsort``; None keeps numpy's own (the release as shipped).

    Yields:
        {"util", "depth_pc_util", "ovmap_util", ...}: the release's modules, and "main" its
        entry module once ``import_main`` is called.
    """
    release = Path(release).resolve()
    if not (release / "utils" / "util.py").is_file():
        raise FidelityError(f"{release} has no utils/util.py: not a clone of the release")
    if check:
        check_release_modules()
    saved_modules = {k: sys.modules.get(k) for k in _RELEASE_NAMES}
    saved = (torch.Tensor.cuda, multiprocessing.Pool, torch.load, list(sys.path))
    stubs = release_stubs()
    load = trusted_torch_load(torch.load, trusted_dir)
    try:
        for name in _RELEASE_NAMES:
            sys.modules.pop(name, None)
        sys.modules.update(stubs)
        sys.path.insert(0, str(release))
        torch.Tensor.cuda = lambda self, *a, **k: self
        multiprocessing.Pool = SerialPool
        torch.load = load
        with _plot_stubs():
            mods = {
                "util": importlib.import_module("utils.util"),
                "depth_pc_util": importlib.import_module("utils.depth_pc_util"),
            }
        if argsort is not None:
            mods["util"].np = _NumpyArgsort(argsort)
        yield mods
    finally:
        torch.Tensor.cuda, multiprocessing.Pool, torch.load = saved[:3]
        sys.path[:] = saved[3]
        for name in list(sys.modules):
            if name in _RELEASE_NAMES or name.split(".")[0] in ("utils",):
                sys.modules.pop(name, None)
        for name, module in saved_modules.items():
            if module is not None:
                sys.modules[name] = module
            else:
                sys.modules.pop(name, None)


_RELEASE_NAMES = (
    "pointops",
    "segment_anything",
    "utils",
    "utils.util",
    "utils.depth_pc_util",
    "utils.ovmap_util",
    "ovmap_release_main",
    "sam3d_release_main",
)


@contextlib.contextmanager
def _plot_stubs() -> Iterator[None]:
    """``ONLY_IMPORTED`` modules that are absent, as stubs in ``sys.modules`` only while the
    release's modules are imported (a stub left there would mislead other libraries that look
    for pandas, e.g. scikit-learn's dataframe checks)."""
    added = [
        name
        for name in ONLY_IMPORTED
        if name not in sys.modules and importlib.util.find_spec(name.split(".")[0]) is None
    ]
    for name in added:
        sys.modules[name] = _stub(name)
    try:
        yield
    finally:
        for name in added:
            sys.modules.pop(name, None)


def import_release_module(name: str, path: Path) -> types.ModuleType:
    """Imports the release's entry file ``path`` (e.g. ``ovmap.py``) under ``name`` — inside
    ``release_environment``; a name that cannot clash with a package of this project."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    with _plot_stubs():
        spec.loader.exec_module(module)
    return module


# ------------------------------------------------------------------ the release's scene files
class ReleaseScene(NamedTuple):
    """Where a scene written in a release's layout lies (all under one working folder)."""

    work: Path
    rgb_path: Path
    pcd_path: Path
    mask_path: Path
    save_path: Path
    segs_json: Path


def release_mask_ids(labels: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """(H, W) int16 mask ids as the release's CropFormer export stores them: 0..K-1 by
    ascending score (``get_cropformer``'s ``np.argsort``; equal scores in id order), only the
    masks that keep a pixel (``num_to_natural``), -1 = no mask.

    Args:
        labels: (H, W) int ids 0 = none, 1..M (one mask per pixel, as painted).
        scores: (M,) score of id i + 1.

    Example:
        >>> release_mask_ids(np.array([[1, 2, 0, 3]]), np.array([0.9, 0.8, 0.95])).tolist()
        [[1, 0, -1, 2]]
    """
    labels = np.asarray(labels, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    order = np.argsort(scores, kind="stable")  # ascending: rank r → id order[r] + 1
    rank = np.empty(scores.shape[0] + 1, np.int64)
    rank[0] = -1
    rank[order + 1] = np.arange(scores.shape[0])
    ranked = rank[labels]  # (H, W) rank of each pixel's mask, -1 none
    present = np.unique(ranked[ranked >= 0])
    lut = np.full(scores.shape[0] + 1, -1, np.int64)
    lut[present + 1] = np.arange(present.shape[0])
    return lut[ranked + 1].astype(np.int16)


def write_release_mask_png(path: Path, ids: np.ndarray) -> None:
    """The release's saved mask PNG: 16-bit, ids as int16 bits (-1 = 65535), which its
    ``get_pcd`` reads back with ``np.array(Image.open(path), dtype=np.int16)``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(ids, dtype=np.int16).view(np.uint16)).save(path, format="PNG")


def _as_4x4(path: Path) -> np.ndarray:
    m = np.loadtxt(path)
    if m.shape == (4, 4):
        return m
    out = np.eye(4)
    out[:3, :3] = m[:3, :3]
    return out


def write_release_scene(
    work: Path,
    name: str,
    source: Path,
    stems: list[str],
    masks: dict[str, np.ndarray],
    points: np.ndarray,
    colors: np.ndarray,
    segments: np.ndarray,
    color_ext: str = ".jpg",
) -> ReleaseScene:
    """Writes one scene in the layout the released OV-MAP reads (``ovmap.py``'s ``seg_pcd``,
    ``utils/ovmap_util.py``'s ``get_pcd``, ``scripts/build_ovmap.sh``), under ``work``:

    - ``rgb/<name>/{color,depth,pose}/<stem>``: the ScanNet-format ``source`` folder's own files
      of the frames ``stems`` (symbolic links), and ``intrinsics/intrinsic_depth.txt``
      (4×4, its ``[0, 3]`` / ``[1, 3]`` offsets read as well);
    - ``pcd/val/<name>.ply`` (the scene points, read with ``o3d.io.read_point_cloud``) and
      ``.pth`` (``{"coord", "color"}``, read when the synthetic depth is built);
    - ``masks/<name>/<stem>.png``: ``masks[stem]`` (``release_mask_ids``), which ``get_pcd``
      reads back in place of running CropFormer;
    - the mesh segmentation ``seg_pcd`` opens relative to its working folder,
      ``data/scannetv2/input/org_process/mesh_segmentation/0.05_20/<name>_vh_clean_2.0.050000.segs.json``.

    Args:
        work: the run's working folder (the release runs with it as its current folder).
        name: the scene name.
        source: the ScanNet-format scene folder (``color/ depth/ pose/ intrinsic/``).
        stems: frame file stems to copy, in any order.
        masks: stem → (H, W) int16 release mask ids at the depth resolution.
        points: (N, 3) scene points; colors (N, 3) uint8; segments (N,) superpoint ids.
        color_ext: the colour files' extension.
    """
    import open3d as o3d

    work = Path(work)
    rgb = work / "rgb" / name
    for sub in ("color", "depth", "pose", "intrinsics"):
        (rgb / sub).mkdir(parents=True, exist_ok=True)
    for stem in stems:  # linked, not copied: a ScanNet scene has thousands of frames
        for sub, ext in (("color", color_ext), ("depth", ".png"), ("pose", ".txt")):
            link = rgb / sub / f"{stem}{'.jpg' if sub == 'color' else ext}"
            link.unlink(missing_ok=True)
            link.symlink_to((source / sub / f"{stem}{ext}").resolve())
    k = _as_4x4(source / "intrinsic" / "intrinsic_depth.txt")
    np.savetxt(rgb / "intrinsics" / "intrinsic_depth.txt", k, fmt="%.17g")
    for stem, ids in masks.items():
        write_release_mask_png(work / "masks" / name / f"{stem}.png", ids)
    pcd_dir = work / "pcd" / "val"
    pcd_dir.mkdir(parents=True, exist_ok=True)
    pts = np.asarray(points, dtype=np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64) / 255.0)
    o3d.io.write_point_cloud(str(pcd_dir / f"{name}.ply"), cloud, write_ascii=False)
    torch.save(
        {"coord": np.asarray(points, np.float32), "color": np.asarray(colors)},
        pcd_dir / f"{name}.pth",
    )
    segs = work / "data/scannetv2/input/org_process/mesh_segmentation/0.05_20"
    segs.mkdir(parents=True, exist_ok=True)
    segs_json = segs / f"{name}_vh_clean_2.0.050000.segs.json"
    segs_json.write_text(
        json.dumps({"sceneId": name, "segIndices": np.asarray(segments).astype(int).tolist()})
    )
    (work / "save").mkdir(exist_ok=True)
    return ReleaseScene(work, work / "rgb", work / "pcd", work / "masks", work / "save", segs_json)


# ------------------------------------------------------------------ comparisons
def adjusted_rand_index(a, b) -> float:
    """ARI of two labelings of the same items (every value a label, -1 included), 1.0 for
    identical partitions; 1.0 when both put everything in one cluster.

    Example:
        >>> adjusted_rand_index([0, 0, 1, 1], [5, 5, -1, -1]), round(adjusted_rand_index([0, 0, 1, 1], [0, 1, 0, 1]), 3)
        (1.0, -0.5)
    """
    a, b = np.asarray(a).reshape(-1), np.asarray(b).reshape(-1)
    n = a.shape[0]
    if n != b.shape[0]:
        raise ValueError(f"labelings differ in length: {n} and {b.shape[0]}")
    if n < 2:
        return 1.0
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    _, nij = np.unique(ia.astype(np.int64) * (ib.max() + 1) + ib, return_counts=True)

    def pairs(x):
        x = x.astype(np.float64)
        return float((x * (x - 1) / 2).sum())

    sum_ij = pairs(nij)
    sum_a, sum_b = pairs(np.bincount(ia)), pairs(np.bincount(ib))
    expected = sum_a * sum_b / (n * (n - 1) / 2)
    top = (sum_a + sum_b) / 2
    if top == expected:
        return 1.0
    return float((sum_ij - expected) / (top - expected))


def same_partition(a, b) -> bool:
    """Whether two labelings are the same partition (equal up to renaming the labels)."""
    a, b = np.asarray(a).reshape(-1), np.asarray(b).reshape(-1)
    if a.shape != b.shape:
        return False
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def match_points(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, float]:
    """For each row of ``a``, the row of ``b`` at the same place (nearest within ``tol``
    metres, -1 none), and the largest distance of the matched pairs.

    Example:
        >>> match_points(np.array([[0.0, 0, 0], [1, 0, 0]]), np.array([[1.0, 0, 0]]))[0].tolist()
        [-1, 0]
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), -1, np.int64), 0.0
    dist, idx = cKDTree(b).query(a, k=1, distance_upper_bound=tol)
    found = np.isfinite(dist)
    out = np.where(found, idx, -1).astype(np.int64)
    return out, float(dist[found].max()) if found.any() else 0.0
