"""``scripts/fidelity/maskclustering_release.py``: its stand-ins and pieces, and — given a clone
of the released MaskClustering (PKU-EPIC/MaskClustering) in ``OVMAP_RELEASE_MASKCLUSTERING`` —
the release run end to end on the tiny scene beside ``experiment=baseline_maskclustering``.

The pieces need no clone: the CPU stand-in for pytorch3d's ``ball_query`` against a literal
loop of its kernel (ties, the strict radius, K, padded batches), the uint8 mask ids the release
reads back, the environment that imports a release (on a fake one here) and undoes itself, the
scores of overlapping objects, and the comparisons.
"""

from __future__ import annotations

import doctest
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts" / "fidelity"))

import fidelity_common as fc  # noqa: E402
import maskclustering_release as mr  # noqa: E402


def _kernel_loop(p1, p2, l1, l2, k, radius):
    """pytorch3d's ``BallQueryCpu`` as a plain loop: per query, the reference points in index
    order, ``dist2 = 0; dist2 += diff * diff`` in float32, kept while ``dist2 < radius²`` (the
    float32 product) until ``k`` are found."""
    n, p, dim = p1.shape
    r2 = np.float32(np.float32(radius) * np.float32(radius))
    idx = np.full((n, p, k), -1, np.int64)
    dists = np.zeros((n, p, k), np.float32)
    for b in range(n):
        for i in range(l1[b]):
            count = 0
            for j in range(l2[b]):
                if count >= k:
                    break
                d2 = np.float32(0.0)
                for d in range(dim):
                    diff = np.float32(p1[b, i, d] - p2[b, j, d])
                    d2 = np.float32(d2 + np.float32(diff * diff))
                if d2 < r2:
                    idx[b, i, count] = j
                    dists[b, i, count] = d2
                    count += 1
    return idx, dists


def _lattice_batch(rng):
    """Queries and references on a 1 cm lattice (many pairs exactly one radius apart, many
    equal distances), duplicated reference points, jitter on some, and padded batches."""
    grid = np.stack(np.meshgrid(*[np.arange(6)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.01
    n, p1n, p2n = 3, 30, 180
    p1 = np.zeros((n, p1n, 3), np.float32)
    p2 = np.zeros((n, p2n, 3), np.float32)
    l1 = np.array([30, 17, 0])
    l2 = np.array([180, 120, 50])
    for b in range(n):
        ref = grid[rng.choice(len(grid), l2[b], replace=True)]  # duplicates: exact ties
        ref[::7] += rng.normal(0, 0.002, (len(ref[::7]), 3))
        qry = grid[rng.choice(len(grid), l1[b])]
        qry[::3] += rng.normal(0, 0.004, (len(qry[::3]), 3))
        p2[b, : l2[b]] = ref
        p1[b, : l1[b]] = qry
        p2[b, l2[b] :] = 0.011  # padding that would be in range if it were read
        p1[b, l1[b] :] = 0.012
    return p1, p2, l1, l2


@pytest.mark.parametrize("k", [20, 3])
def test_ball_query_equals_the_kernel_loop(k):
    """First ``k`` in index order (not the nearest), strict float32 radius, -1 / 0 padding,
    rows past ``lengths1`` and references past ``lengths2`` untouched."""
    rng = np.random.default_rng(0)
    p1, p2, l1, l2 = _lattice_batch(rng)
    want_idx, want_d = _kernel_loop(p1, p2, l1, l2, k, 0.03)
    got = fc.ball_query(
        torch.from_numpy(p1),
        torch.from_numpy(p2),
        torch.from_numpy(l1),
        torch.from_numpy(l2),
        K=k,
        radius=0.03,
        return_nn=True,
    )
    assert got.idx.dtype == torch.int64 and got.dists.dtype == torch.float32
    assert got.idx.shape == (3, 30, k)
    np.testing.assert_array_equal(got.idx.numpy(), want_idx)
    np.testing.assert_array_equal(got.dists.numpy(), want_d)
    used = want_idx >= 0
    assert used.any() and (~used).any()
    if k == 3:  # some queries have more than k points in range: truncated in index order
        assert used.all(axis=2).sum() > 0
    nn = got.knn.numpy()
    for b in range(3):
        np.testing.assert_array_equal(nn[b][used[b]], p2[b][want_idx[b][used[b]]])
    assert (nn[~used] == 0).all()


def test_ball_query_radius_is_strict():
    """A reference exactly one radius away (float32 d2 == r2) is left out; a hair nearer is in."""
    r = np.float32(0.03)
    q = torch.zeros(1, 1, 3)
    ref = torch.tensor([[[0.03, 0.0, 0.0], [np.nextafter(r, np.float32(0)), 0.0, 0.0]]])
    d2 = np.float32(np.float32(-r) * np.float32(-r))
    assert d2 == np.float32(r * r)  # the first is exactly on the sphere in float32
    got = fc.ball_query(q, ref, K=5, radius=0.03, return_nn=False)
    assert got.idx[0, 0].tolist() == [1, -1, -1, -1, -1]
    assert got.knn is None


def test_ball_query_without_lengths_and_empty_inputs():
    rng = np.random.default_rng(1)
    p1 = rng.random((2, 8, 3), dtype=np.float32) * 0.1
    p2 = rng.random((2, 40, 3), dtype=np.float32) * 0.1
    want, _ = _kernel_loop(p1, p2, [8, 8], [40, 40], 5, 0.05)
    got = fc.ball_query(torch.from_numpy(p1), torch.from_numpy(p2), K=5, radius=0.05)
    np.testing.assert_array_equal(got.idx.numpy(), want)
    empty = fc.ball_query(torch.zeros(1, 0, 3), torch.zeros(1, 4, 3), K=2, radius=0.1)
    assert empty.idx.shape == (1, 0, 2)
    with pytest.raises(ValueError, match="batch"):
        fc.ball_query(torch.zeros(2, 1, 3), torch.zeros(1, 1, 3))


def test_mask_png_reads_back_as_uint8_ids(tmp_path):
    """ovmap's labels → the PNG the release reads with ``cv2.imread(..., IMREAD_UNCHANGED)``
    (PIL here: the same 8-bit grey image) → ids whose lookup gives ovmap's labels back; ids
    above 255 renumbered in order; more than 255 masks refused."""
    labels = np.array([[0, 3, 3, 7], [300, 7, 0, 3]])
    ids, lut = mr.release_mask_ids(labels)
    path = tmp_path / "0.png"
    Image.fromarray(ids).save(path)
    back = np.array(Image.open(path))
    assert back.dtype == np.uint8
    assert lut[back].tolist() == labels.tolist()
    assert np.argsort(lut[1:]).tolist() == list(range(3))  # order kept
    small, same = mr.release_mask_ids(np.array([[0, 5, 2]]))
    assert small.tolist() == [[0, 5, 2]] and same[small].tolist() == [[0, 5, 2]]
    with pytest.raises(fc.FidelityError, match="255"):
        mr.release_mask_ids(np.arange(257).reshape(1, -1) * 2)


FAKE = {
    "graph/construction.py": (
        "import torch\nfrom pytorch3d.ops import ball_query\n"
        "def process_masks(frame_list, gl, pimm, boundary, *rest):\n"
        "    return torch.zeros(1, 1), torch.zeros(1, 1), []\n"
        "def mask_graph_construction(*a):\n    return process_masks([0], [(0, 1)], None, set())\n"
    ),
    "graph/iterative_clustering.py": "def iterative_clustering(*a):\n    return []\n",
    "utils/post_process.py": "def post_process(*a):\n    return None\n",
    "utils/mask_backprojection.py": (
        "import torch\nfrom pytorch3d.ops import ball_query\n"
        "def probe():\n    return torch.ones(2).cuda(), ball_query\n"
    ),
    "utils/config.py": (
        "import json\ndef get_args():\n"
        "    with open('configs/scannet.json') as f:\n        return json.load(f)\n"
    ),
    "main.py": "from utils.config import get_args\n",
    "configs/scannet.json": '{"step": 10}',
}


def test_environment_imports_the_clone_and_undoes_itself(tmp_path):
    release = tmp_path / "MaskClustering"
    for rel_path, text in FAKE.items():
        (release / rel_path).parent.mkdir(parents=True, exist_ok=True)
        (release / rel_path).write_text(text)
    work = tmp_path / "work"
    work.mkdir()
    (work / "configs").symlink_to(release / "configs")
    cwd, cuda = os.getcwd(), torch.Tensor.cuda
    before = {k: v for k, v in sys.modules.items() if k.split(".")[0] in mr.RELEASE_PACKAGES}
    with mr.maskclustering_environment(release, work, check=False) as rel:
        assert Path(os.getcwd()).resolve() == work.resolve()
        ones, bq = rel.backprojection.probe()
        assert ones.device.type == "cpu"  # Tensor.cuda is a no-op
        assert bq(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3), K=1, radius=0.1).idx.item() == 0
        assert rel.seen["ball_query_calls"] == 1
        assert rel.config.get_args() == {"step": 10}
        rel.construction.mask_graph_construction()
        assert rel.seen["global_frame_mask_list"] == [(0, 1)]
        assert rel.seen["undersegment_mask_ids"] == []
    assert os.getcwd() == cwd and torch.Tensor.cuda is cuda
    after = {k: v for k, v in sys.modules.items() if k.split(".")[0] in mr.RELEASE_PACKAGES}
    assert after == before


def test_environment_refuses_a_folder_that_is_not_the_release(tmp_path):
    with pytest.raises(fc.FidelityError, match="not a clone"):
        with mr.maskclustering_environment(tmp_path, tmp_path, check=False):
            pass


def test_overlapping_objects_are_scored_as_masks():
    """Two predictions sharing points are both evaluated (a labelling per point could not
    hold them): one per GT instance, each exact → AP 1."""
    gt = np.array([2001] * 150 + [4001] * 150)
    a = np.arange(0, 150)
    b = np.arange(150, 300)
    assert mr.class_agnostic_ap([a, b], gt, "s")["ap"] == 1.0
    both = mr.class_agnostic_ap([a, np.arange(0, 300), b], gt, "s")
    assert 0.0 < both["ap"] < 1.0  # the union is a false positive


def test_compare_counts_and_partitions():
    claims = {(0, 1): np.array([1, 2, 3]), (0, 2): np.array([4, 5]), (1, 1): np.array([6])}
    ours_claims = {(0, 1): np.array([1, 2]), (0, 2): np.array([4, 5]), (1, 3): np.array([7])}
    labels = [np.array([[1, 2]]), np.array([[1, 3]])]
    layout = mr.Layout(Path("."), "s", Path("."), [], [], (2, 1), labels)
    rel = {
        "frame_list": [0, 1],
        "claims": claims,
        "nodes": [[(0, 1), (1, 1)], [(0, 2)]],
        "objects": {"objects": [{"point_ids": np.array([1, 2, 3, 6])}]},
        "objects_sorted_points": {"objects": [{"point_ids": np.array([6, 3, 2, 1])}]},
    }
    ours = {
        "claims": ours_claims,
        "nodes": [[(0, 1)], [(0, 2)]],
        "objects": [np.array([1, 2, 3, 6])],
    }
    res = mr.compare(rel, ours, layout, 8)
    assert res["frames"][0]["both"] == 2 and res["frames"][0]["identical_claims"] == 1
    assert res["frames"][0]["jaccard_min"] == pytest.approx(2 / 3)
    assert res["frames"][1]["both"] == 0
    assert res["masks_kept"] == {"release": 3, "ours": 3, "both": 2, "identical_claims": 1}
    assert res["nodes"]["masks_in_nodes_both"] == 2 and res["nodes"]["same_partition"]
    assert res["nodes"]["masks_in_release_nodes_only"] == 1
    assert res["objects"]["identical"] and res["objects"]["ari_points"] == 1.0
    assert res["objects_sorted_points"]["same_set"]


def test_maskclustering_release_doctests():
    assert doctest.testmod(mr).failed == 0


RELEASE = os.environ.get("OVMAP_RELEASE_MASKCLUSTERING")


@pytest.mark.slow
@pytest.mark.skipif(
    not RELEASE,
    reason="OVMAP_RELEASE_MASKCLUSTERING is not set (the path of a clone of PKU-EPIC/MaskClustering)",
)
def test_release_runs_on_tiny(tmp_path):
    """The released MaskClustering's own stages on the tiny scene: what its dataset reads is
    what ovmap's frames hold, ``main.py``'s ``main`` exports the same objects as the staged
    run, and the saved results read back; beside ovmap's pipeline where it exists."""
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "fidelity" / "maskclustering_release.py"),
            *("--release", RELEASE, "--preset", "tiny", "--seed", "0", "--exact-pose-text"),
            *("--out", str(tmp_path)),
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    record = json.loads((tmp_path / "synthetic_tiny_s0.json").read_text())
    rel = record["release"]
    inputs = rel["inputs"]
    assert inputs["frame_list"] == list(range(20))
    assert inputs["depth_pixels_differ"] == 0 and inputs["mask_pixels_differ"] == 0
    assert inputs["pose_max_diff"] == 0.0 and inputs["points_max_diff"] == 0.0
    assert rel["main_equals_stages"] is True
    assert rel["masks_kept"] > 0 and len(rel["objects"]) > 0
    with np.load(tmp_path / "synthetic_tiny_s0.npz") as f:
        assert len(f["release_object_offsets"]) == len(rel["objects"]) + 1
        assert len(f["release_claim_keys"]) == rel["masks_kept"]
    assert record["ap"]["release"] is not None
    if record["ours_ran"]:
        cmp = record["comparison"]
        assert cmp["masks_kept"]["both"] >= 0.95 * cmp["masks_kept"]["release"], proc.stdout
