"""``std_sort_order`` against GCC libstdc++'s own ``std::sort``: recorded permutations, and g++."""

import hashlib
import shutil
import subprocess

import numpy as np
import pytest

from ovmap.errors import InputError
from ovmap.ops.stdsort import std_sort_order

# An array of the Segmentator's edge struct sorted as it sorts it (by weight); prints, for each
# case read from stdin ("n w_0 ... w_{n-1}"), the original index of each sorted element.
SORT_PERMUTATION_CPP = r"""
#include <algorithm>
#include <cstdio>
#include <vector>
typedef struct { float w; int a, b; } edge;
bool operator<(const edge &a, const edge &b) { return a.w < b.w; }
int main() {
  long n;
  while (scanf("%ld", &n) == 1) {
    std::vector<edge> e(n);
    for (long i = 0; i < n; i++) { scanf("%f", &e[i].w); e[i].a = (int)i; e[i].b = 0; }
    std::sort(e.data(), e.data() + n);
    for (long i = 0; i < n; i++) printf(i ? " %d" : "%d", e[i].a);
    printf("\n");
  }
}
"""

# McIlroy's antiquicksort adversary run against g++ 12.2's std::sort (n = 40): its introsort
# hits the depth limit on this input and heap-sorts; halved, the input ties in pairs.
KILLER_40 = [38, 1, 36, 3, 34, 5, 32, 7, 37, 9, 33, 11, 39, 13, 31, 15, 35, 17, 20, 19]
KILLER_40 += [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 30, 27, 28, 25, 26, 23, 24, 21, 22, 29]


def _ints(text):
    return [int(x) for x in text.split()]


def _digits(text):
    return np.array([int(c) for c in text], dtype=np.float32)


# (weights, the permutation std::sort left them in), recorded from g++ 12.2.0 (Debian
# 12.2.0-14, libstdc++ 12) with SORT_PERMUTATION_CPP.
RECORDED = {
    "20 in 3 values": (
        _digits("21100000021211221112"),
        _ints("3 4 5 6 7 8 1 18 17 16 13 12 10 2 11 14 15 9 0 19"),
    ),
    "40 adversarial (heap-sort fallback)": (
        (np.array(KILLER_40) // 2).astype(np.float32),
        _ints(
            "1 20 3 21 5 22 7 23 9 24 11 25 13 26 15 27 17 28 19 29 "
            "18 37 35 38 36 33 31 34 39 32 14 30 6 10 16 4 2 8 0 12"
        ),
    ),
    "100 in 4 values": (
        _digits(
            "1233003301311311220033323113010130113021030111032302123120131210121312331022311012"
            "330231132222330023"
        ),
        _ints(
            "84 46 73 19 18 42 50 79 28 40 30 57 37 8 63 96 5 4 97 33 43 72 "
            "39 77 44 45 31 68 52 66 55 64 58 60 62 88 0 9 11 12 14 15 35 87 "
            "34 25 26 78 29 80 91 98 93 92 75 1 65 74 90 69 85 81 61 56 53 51 "
            "23 17 48 16 38 21 99 86 20 89 13 10 7 94 95 6 3 2 22 83 82 24 "
            "27 32 36 76 41 47 71 70 49 67 54 59"
        ),
    ),
}

# Larger cases: weights from numpy's generator (seed, values, n), the sha256 of the weights
# (float32 bytes) and of the recorded permutation (int32 little-endian bytes).
RECORDED_DIGESTS = {
    (2, 8, 1000): (
        "5b92750401dca9cc9034046fa0707a2ad47014f4e521e5625cedcd9a71cfee0f",
        "d24508b1a51f6ee10d2590c079a42617b6757fa8a075c0d012a20acf1c844fd0",
    ),
    (3, 2, 5000): (
        "31d520643690cd49013ab2e1afa85d7c5cb0a193acc235880b13e0b227f00024",
        "928f0fef6ee9caef3e640773d02f2b3097420dd2df2c2ef4fbb12dedf8953e58",
    ),
}


@pytest.mark.parametrize("name", sorted(RECORDED))
def test_std_sort_order_equals_recorded_libstdcxx_permutations(name):
    """Fidelity to libstdc++: permutations ``std::sort`` (g++ 12.2.0) left, not our reading."""
    w, expected = RECORDED[name]
    order = std_sort_order(w)
    assert order.dtype == np.int64 and order.tolist() == expected
    assert order.tolist() != np.argsort(w, kind="stable").tolist()  # the ties do move


@pytest.mark.parametrize("case", sorted(RECORDED_DIGESTS))
def test_std_sort_order_equals_recorded_libstdcxx_digests(case):
    """Fidelity to libstdc++ on 1000 and 5000 heavily tied keys (g++ 12.2.0, by digest)."""
    seed, values, n = case
    w = np.random.default_rng(seed).integers(0, values, n).astype(np.float32)
    weights_digest, order_digest = RECORDED_DIGESTS[case]
    assert hashlib.sha256(w.tobytes()).hexdigest() == weights_digest, "numpy's stream changed"
    order = std_sort_order(w)
    assert hashlib.sha256(order.astype("<i4").tobytes()).hexdigest() == order_digest


def _random_cases(rng):
    cases = [np.zeros(0, np.float32), np.zeros(17, np.float32)]
    for n in (1, 2, 15, 16, 17, 18, 33, 64, 257, 1000, 3000):
        cases += [np.arange(n), np.arange(n)[::-1], np.arange(n) // 5, (np.arange(n) // 5)[::-1]]
        cases += [np.minimum(np.arange(n), n - np.arange(n)), rng.random(n)]
    while len(cases) < 300:
        n = int(rng.integers(0, 3000))
        cases.append(rng.integers(0, int(rng.choice([1, 2, 3, 8, 100, 10**6])), n))
    return [np.asarray(w, np.float32) for w in cases]


@pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++ (libstdc++) on PATH")
def test_std_sort_order_equals_gxx_std_sort_on_random_cases(tmp_path):
    """Fidelity to the libstdc++ on this machine: 300 inputs (sizes 0..3000, sorted, reversed,
    organ-pipe, all equal, few and many distinct keys) sorted by a compiled ``std::sort``."""
    source = tmp_path / "sort_permutation.cpp"
    source.write_text(SORT_PERMUTATION_CPP)
    binary = tmp_path / "sort_permutation"
    subprocess.run(["g++", "-O2", "-o", str(binary), str(source)], check=True)
    cases = _random_cases(np.random.default_rng(0))
    text = "".join(f"{w.size} " + " ".join(repr(float(x)) for x in w) + "\n" for w in cases)
    run = subprocess.run([str(binary)], input=text, capture_output=True, text=True, check=True)
    lines = run.stdout.splitlines()
    assert len(lines) == len(cases)
    for w, line in zip(cases, lines):
        expected = np.array(line.split(), dtype=np.int64)
        assert np.array_equal(std_sort_order(w), expected), f"n = {w.size}"


def test_std_sort_order_sorts_like_argsort_and_takes_float64():
    w = np.random.default_rng(1).integers(0, 5, 500).astype(np.float64)
    order = std_sort_order(w)
    assert np.array_equal(w[order], np.sort(w)) and sorted(order.tolist()) == list(range(500))


def test_std_sort_order_rejects_bad_input():
    with pytest.raises(InputError, match=r"w must be a \(n,\) float32 or float64 array; got int64"):
        std_sort_order(np.arange(3))
    with pytest.raises(InputError, match=r"got float32 \(2, 2\)"):
        std_sort_order(np.zeros((2, 2), np.float32))
    with pytest.raises(InputError, match="got list"):
        std_sort_order([1.0, 2.0])
    with pytest.raises(InputError, match="no NaN"):
        std_sort_order(np.array([1.0, np.nan], np.float32))


def test_stable_argsort_is_numpys_stable_argsort():
    """The packed-key sort equals ``np.argsort(kind="stable")`` on float32 with many ties,
    negatives, -0.0 beside 0.0, infinities and NaN; other dtypes take the argsort itself."""
    from ovmap.ops.stdsort import stable_argsort, stable_argsort_u32

    rng = np.random.default_rng(0)
    w = (rng.integers(-50, 50, 20000) / 7).astype(np.float32)
    w[::13], w[::17], w[::101], w[::103], w[::211] = -0.0, 0.0, np.inf, -np.inf, np.nan
    assert np.array_equal(stable_argsort(w), np.argsort(w, kind="stable"))
    tiny = np.array([1e-38, -1e-45, 1e-45, -1e-38, 0.0], np.float32)  # subnormals
    assert np.array_equal(stable_argsort(tiny), np.argsort(tiny, kind="stable"))
    wide = rng.random(500)  # float64: the argsort itself
    assert np.array_equal(stable_argsort(wide), np.argsort(wide, kind="stable"))
    keys = rng.integers(0, 1 << 32, 5000, dtype=np.uint64).astype(np.uint32)
    keys[::3] = keys[0]
    assert np.array_equal(stable_argsort_u32(keys), np.argsort(keys, kind="stable"))
