"""libstdc++'s ``std::sort`` as an argsort: the order its introsort leaves elements of equal key.

``std::sort`` is not stable, and the C++ standard does not say where equal elements end up. A
tool that sorts with it (ScanNet's Segmentator sorts its edges by weight) gives results that
depend on that order wherever keys tie. ``std_sort_order`` replays GCC's libstdc++
(``bits/stl_algo.h`` and ``bits/stl_heap.h`` as in GCC 12, the version it is tested against)
move for move on an array of indices, so ``w[std_sort_order(w)]`` lists the elements as
``std::sort`` of an array of structs keyed by ``w`` under ``a.w < b.w`` leaves them:

* ``__introsort_loop``: while a range has more than ``_S_threshold = 16`` elements, the median
  of ``first + 1``, ``mid``, ``last - 1`` moves to ``first`` (``__move_median_to_first``),
  ``__unguarded_partition`` splits the rest about it, the right part is sorted (recursively)
  and the loop goes on with the left; after ``2 ⌊log2 n⌋`` levels a range is heap-sorted
  instead (``__partial_sort`` = ``__make_heap`` + ``__sort_heap``, with ``__adjust_heap`` and
  ``__push_heap`` as libstdc++ writes them);
* ``__final_insertion_sort``: ``__insertion_sort`` on the first 16, then
  ``__unguarded_insertion_sort`` on the rest.

Other standard libraries (libc++, MSVC) order ties differently; this is libstdc++'s order only.
"""

from __future__ import annotations

import numba
import numpy as np

from ovmap.errors import InputError

_THRESHOLD = 16  # libstdc++'s _S_threshold


@numba.njit(cache=True, nogil=True)
def _move_median_to_first(perm, w, result, a, b, c):
    pa, pb, pc = w[perm[a]], w[perm[b]], w[perm[c]]
    if pa < pb:
        if pb < pc:
            pick = b
        elif pa < pc:
            pick = c
        else:
            pick = a
    elif pa < pc:
        pick = a
    elif pb < pc:
        pick = c
    else:
        pick = b
    perm[result], perm[pick] = perm[pick], perm[result]


@numba.njit(cache=True, nogil=True)
def _unguarded_partition(perm, w, first, last, pivot):
    key = w[perm[pivot]]  # the pivot stays at ``pivot`` (outside [first, last)) throughout
    while True:
        while w[perm[first]] < key:
            first += 1
        last -= 1
        while key < w[perm[last]]:
            last -= 1
        if not first < last:
            return first
        perm[first], perm[last] = perm[last], perm[first]
        first += 1


@numba.njit(cache=True, nogil=True)
def _push_heap(perm, w, first, hole, top, value):
    parent = (hole - 1) // 2
    while hole > top and w[perm[first + parent]] < w[value]:
        perm[first + hole] = perm[first + parent]
        hole = parent
        parent = (hole - 1) // 2
    perm[first + hole] = value


@numba.njit(cache=True, nogil=True)
def _adjust_heap(perm, w, first, hole, length, value):
    top = hole
    child = hole
    while child < (length - 1) // 2:
        child = 2 * (child + 1)
        if w[perm[first + child]] < w[perm[first + child - 1]]:
            child -= 1
        perm[first + hole] = perm[first + child]
        hole = child
    if (length & 1) == 0 and child == (length - 2) // 2:
        child = 2 * (child + 1)
        perm[first + hole] = perm[first + child - 1]
        hole = child - 1
    _push_heap(perm, w, first, hole, top, value)


@numba.njit(cache=True, nogil=True)
def _heap_sort(perm, w, first, last):
    """``__partial_sort(first, last, last)``: ``__make_heap`` then ``__sort_heap``."""
    length = last - first
    if length >= 2:  # __make_heap
        parent = (length - 2) // 2
        while True:
            _adjust_heap(perm, w, first, parent, length, perm[first + parent])
            if parent == 0:
                break
            parent -= 1
    while last - first > 1:  # __sort_heap: __pop_heap(first, last - 1, last - 1)
        last -= 1
        value = perm[last]
        perm[last] = perm[first]
        _adjust_heap(perm, w, first, 0, last - first, value)


@numba.njit(cache=True, nogil=True)
def _unguarded_linear_insert(perm, w, last):
    value = perm[last]
    key = w[value]
    prev = last - 1
    while key < w[perm[prev]]:
        perm[last] = perm[prev]
        last = prev
        prev -= 1
    perm[last] = value


@numba.njit(cache=True, nogil=True)
def _insertion_sort(perm, w, first, last):
    if first == last:
        return
    for i in range(first + 1, last):
        if w[perm[i]] < w[perm[first]]:
            value = perm[i]
            for j in range(i, first, -1):  # move_backward(first, i, i + 1)
                perm[j] = perm[j - 1]
            perm[first] = value
        else:
            _unguarded_linear_insert(perm, w, i)


@numba.njit(cache=True, nogil=True)
def _std_sort_perm(w):
    n = w.shape[0]
    perm = np.arange(n)
    if n == 0:
        return perm
    depth0 = 0  # 2 * __lg(n)
    while (n >> (depth0 + 1)) > 0:
        depth0 += 1
    depth0 *= 2
    # __introsort_loop's recursion as a stack: each range's parts are disjoint, so the order in
    # which they are sorted does not change the result; both parts of a split get depth - 1.
    stack = np.empty((2 * 64 + 8, 3), np.int64)
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, n, depth0
    top = 1
    while top > 0:
        top -= 1
        first, last, depth = stack[top, 0], stack[top, 1], stack[top, 2]
        while last - first > _THRESHOLD:
            if depth == 0:
                _heap_sort(perm, w, first, last)
                break
            depth -= 1
            mid = first + (last - first) // 2
            _move_median_to_first(perm, w, first, first + 1, mid, last - 1)
            cut = _unguarded_partition(perm, w, first + 1, last, first)
            stack[top, 0], stack[top, 1], stack[top, 2] = cut, last, depth
            top += 1
            last = cut
    if n > _THRESHOLD:  # __final_insertion_sort
        _insertion_sort(perm, w, 0, _THRESHOLD)
        for i in range(_THRESHOLD, n):
            _unguarded_linear_insert(perm, w, i)
    else:
        _insertion_sort(perm, w, 0, n)
    return perm


def std_sort_order(w: np.ndarray) -> np.ndarray:
    """The permutation ``std::sort`` (GCC's libstdc++) applies to elements keyed by ``w``.

    Sorting an array of structs ``s`` with ``std::sort(s, s + n, [](x, y) { return x.w < y.w; })``
    leaves ``s_sorted[i] = s[order[i]]``. ``w[order]`` is ascending like ``np.argsort``; among
    equal keys the order is the introsort's (not stable), libstdc++'s exactly.

    Args:
        w: (n,) float32 or float64 keys (compared in their own dtype), no NaN.

    Returns:
        (n,) int64 ``order``.

    Raises:
        InputError: ``w`` not one-dimensional real floats, or with NaN (``<`` is then not a
            strict weak order and ``std::sort``'s behaviour is undefined).

    Example:
        >>> w = np.zeros(17, np.float32)  # all tied: the introsort still moves them
        >>> std_sort_order(w)[:5].tolist(), np.argsort(w, kind="stable")[:5].tolist()
        ([8, 16, 15, 14, 13], [0, 1, 2, 3, 4])
    """
    if not isinstance(w, np.ndarray) or w.ndim != 1 or w.dtype not in (np.float32, np.float64):
        got = f"{w.dtype} {w.shape}" if isinstance(w, np.ndarray) else type(w).__name__
        raise InputError(f"w must be a (n,) float32 or float64 array; got {got}")
    nan = int(np.isnan(w).sum())
    if nan:
        raise InputError(f"w must have no NaN (std::sort is undefined then); got {nan} NaN")
    return _std_sort_perm(np.ascontiguousarray(w))


def float_order_key(w: np.ndarray) -> np.ndarray:
    """(n,) uint32 keys in the order of the (n,) float32 ``w``: the bits with negatives flipped
    and -0.0 taken as 0.0, so equal floats get equal keys and a positive NaN sorts last.

    Example:
        >>> k = float_order_key(np.array([1.5, -2.0, -0.0, 0.0, -1.0], np.float32))
        >>> np.argsort(k, kind="stable").tolist()
        [1, 4, 2, 3, 0]
    """
    u = (w + np.float32(0)).view(np.uint32)  # + 0 turns -0.0 into 0.0
    return np.where(u >> np.uint32(31), ~u, u | np.uint32(1 << 31))


def stable_argsort_u32(key: np.ndarray) -> np.ndarray:
    """``np.argsort(key, kind="stable")`` of (n,) uint32 keys, n < 2³², ~10× faster: each key
    packed above its index into one uint64, which an unstable ``np.sort`` (numpy's vectorised
    quicksort) orders exactly as the stable argsort does (ties by index).

    Example:
        >>> stable_argsort_u32(np.array([3, 1, 3, 0], np.uint32)).tolist()
        [3, 1, 0, 2]
    """
    packed = (key.astype(np.uint64) << np.uint64(32)) | np.arange(key.shape[0], dtype=np.uint64)
    packed.sort()
    return (packed & np.uint64(0xFFFFFFFF)).astype(np.int64)


def stable_argsort(w: np.ndarray) -> np.ndarray:
    """``np.argsort(w, kind="stable")``, ~10× faster for (n,) float32 keys (``float_order_key``
    then ``stable_argsort_u32``); other dtypes and shapes, and 2³² keys or more, take the stable
    argsort itself. NaN goes last, as numpy's (a positive NaN: keys with a negative NaN are not
    meant for it).

    Example:
        >>> w = np.array([0.5, -1.0, 0.5, -0.0, 0.0], np.float32)
        >>> stable_argsort(w).tolist(), np.argsort(w, kind="stable").tolist()
        ([1, 3, 4, 0, 2], [1, 3, 4, 0, 2])
    """
    if w.ndim != 1 or w.dtype != np.float32 or w.shape[0] >= 1 << 32:
        return np.argsort(w, kind="stable")
    return stable_argsort_u32(float_order_key(w))
