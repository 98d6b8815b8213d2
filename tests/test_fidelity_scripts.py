"""The fidelity scripts (``scripts/fidelity/``): their own pieces, and — given a clone of the
released OV-MAP code in ``OVMAP_RELEASE_OVMAP`` — the release's labels against ours.

The pieces need no clone: the CPU stand-in for pointops' CUDA kNN against a literal port of its
kernel and a brute-force search, the serial pool, the release-layout writer's files read back
the way the release reads them, the environment that imports a release (on a fake one here),
and the comparisons. Only the end-to-end test runs the release itself: fidelity is shown
against the peer's own behaviour, never against our reading of it.
"""

from __future__ import annotations

import doctest
import json
import multiprocessing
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


def _brute_nearest(ref: np.ndarray, qry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest ``ref`` row of each ``qry`` row by float32 ``(dx² + dy²) + dz²``, the
    lowest index among equals: a plain loop."""
    idx = np.empty(len(qry), np.int64)
    dist = np.empty(len(qry), np.float32)
    for i, q in enumerate(qry):
        d = (q[None, :] - ref).astype(np.float32)
        d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
        idx[i] = int(np.flatnonzero(d2 == d2.min())[0])
        dist[i] = np.sqrt(d2.min(), dtype=np.float32)
    return idx, dist


def _tied_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """float32 points on a 1 cm grid (exact ties) with some exact duplicates."""
    pts = rng.integers(0, 12, size=(n, 3)).astype(np.float32) * np.float32(0.01)
    pts[: n // 10] = pts[n // 10 : 2 * (n // 10)]
    return pts


def test_knn_query_equals_kernel_port_and_brute_force():
    rng = np.random.default_rng(0)
    ref = _tied_cloud(rng, 400)
    qry = np.concatenate([_tied_cloud(rng, 300), rng.random((100, 3), dtype=np.float32) * 0.12])
    off, new_off = torch.tensor(len(ref)), torch.tensor(len(qry))
    idx, dist = fc.knn_query(1, torch.from_numpy(ref), off, torch.from_numpy(qry), new_off)
    kidx, kdist = fc.knn_query_kernel(1, torch.from_numpy(ref), off, torch.from_numpy(qry), new_off)
    bidx, bdist = _brute_nearest(ref, qry)
    assert idx.dtype == torch.int32 and dist.dtype == torch.float32
    assert idx.shape == (len(qry), 1)
    assert torch.equal(idx, kidx) and torch.equal(dist, kdist)
    assert np.array_equal(idx[:, 0].numpy(), bidx)
    assert np.array_equal(dist[:, 0].numpy(), bdist)  # plain distance, not squared


def test_knn_query_batches_and_empty_batch():
    """Each query searches its own batch (pointops' cumulative offsets); a batch without
    reference points gives -1 and the kernel's untouched 1e10 (sqrt: 1e5)."""
    rng = np.random.default_rng(1)
    ref = rng.random((50, 3), dtype=np.float32)
    qry = rng.random((30, 3), dtype=np.float32)
    off = torch.tensor([20, 20, 50])  # batch 1 is empty
    new_off = torch.tensor([10, 20, 30])
    idx, dist = fc.knn_query(1, torch.from_numpy(ref), off, torch.from_numpy(qry), new_off)
    kidx, kdist = fc.knn_query_kernel(1, torch.from_numpy(ref), off, torch.from_numpy(qry), new_off)
    assert torch.equal(idx, kidx) and torch.equal(dist, kdist)
    b0, _ = _brute_nearest(ref[:20], qry[:10])
    b2, _ = _brute_nearest(ref[20:], qry[20:])
    assert idx[:10, 0].tolist() == b0.tolist()
    assert idx[20:, 0].tolist() == (b2 + 20).tolist()
    assert (idx[10:20] == -1).all() and torch.allclose(dist[10:20], torch.tensor(1e5))


def test_knn_query_kernel_port_k_neighbours_sorted():
    """k > 1: the kernel's heap gives the k nearest in ascending distance."""
    rng = np.random.default_rng(2)
    ref = rng.random((60, 3), dtype=np.float32)
    idx, dist = fc.knn_query_kernel(4, torch.from_numpy(ref), torch.tensor(60))
    d = ref[:, None, :] - ref[None, :, :]
    d2 = (d[..., 0] ** 2 + d[..., 1] ** 2) + d[..., 2] ** 2
    expect = np.sort(d2, axis=1)[:, :4]
    assert np.allclose(dist.numpy() ** 2, expect, rtol=1e-5, atol=1e-12)
    assert (idx[:, 0].numpy() == np.arange(60)).all()  # itself first
    assert (np.diff(dist.numpy(), axis=1) >= 0).all()


def test_serial_pool_runs_in_order_with_its_initializer():
    seen = []
    with fc.SerialPool(4, initializer=seen.append, initargs=("init",)) as pool:
        out = list(pool.imap(lambda x: x * 2, [3, 1, 2]))
    assert seen == ["init"] and out == [6, 2, 4]


def test_release_mask_ids_and_png_read_back_as_the_release_reads_it(tmp_path):
    labels = np.array([[0, 1, 1, 3], [2, 2, 0, 4]])
    scores = np.array([0.9, 0.75, 0.8, 0.75, 0.99])  # id 5 paints no pixel
    ids = fc.release_mask_ids(labels, scores)
    # ascending score, equal scores in id order (2 before 4), unpainted id 5 left out
    assert ids.tolist() == [[-1, 3, 3, 2], [0, 0, -1, 1]]
    png = tmp_path / "0.png"
    fc.write_release_mask_png(png, ids)
    with Image.open(png) as image:
        assert image.mode == "I;16"
        back = np.array(image, dtype=np.int16)  # as utils/ovmap_util.py's get_pcd reads it
    assert back.dtype == np.int16 and back.tolist() == ids.tolist()


def test_write_release_scene_files(tmp_path):
    """The layout seg_pcd / get_pcd read: frames copied byte for byte, 4×4 depth intrinsics,
    the scene cloud and .pth, the mask PNGs and the segs.json at seg_pcd's relative path."""
    import open3d as o3d

    from ovmap.synthetic import make_synthetic_scene
    from ovmap.testing.writers import write_scannet_scene

    scene = make_synthetic_scene("tiny", seed=0, frames=2, image_size=(24, 32))
    folder = write_scannet_scene(scene, tmp_path / "scannet")
    n = scene.num_points
    masks = {"0": np.full((24, 32), -1, np.int16), "1": np.zeros((24, 32), np.int16)}
    segs = np.arange(n) % 7
    out = fc.write_release_scene(
        tmp_path / "work",
        scene.name,
        folder,
        ["0", "1"],
        masks,
        scene.points.numpy(),
        scene.colors.numpy(),
        segs,
    )
    rgb = out.rgb_path / scene.name
    for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt")):
        for stem in ("0", "1"):
            got = (rgb / sub / f"{stem}.{ext}").read_bytes()
            assert got == (folder / sub / f"{stem}.{ext}").read_bytes()
    k = np.loadtxt(rgb / "intrinsics" / "intrinsic_depth.txt")
    assert k.shape == (4, 4) and np.allclose(k[:3, :3], scene.frames[0].K.double().numpy())
    cloud = o3d.io.read_point_cloud(str(out.pcd_path / "val" / f"{scene.name}.ply"))
    assert np.array_equal(np.asarray(cloud.points), scene.points.double().numpy())
    pth = torch.load(out.pcd_path / "val" / f"{scene.name}.pth", weights_only=False)
    assert np.array_equal(pth["coord"], scene.points.numpy())
    with Image.open(out.mask_path / scene.name / "0.png") as image:
        assert np.array(image, dtype=np.int16).min() == -1
    rel = "data/scannetv2/input/org_process/mesh_segmentation/0.05_20"
    seg_json = out.work / rel / f"{scene.name}_vh_clean_2.0.050000.segs.json"
    assert out.segs_json == seg_json
    assert json.loads(seg_json.read_text())["segIndices"] == segs.tolist()


def test_release_environment_on_a_fake_release(tmp_path):
    """What ``release_environment`` replaces while inside, and that it all comes back."""
    (tmp_path / "utils").mkdir()
    (tmp_path / "utils" / "__init__.py").write_text("")
    (tmp_path / "utils" / "util.py").write_text(
        "import numpy as np\nimport pointops\nimport segment_anything\n"
        "def order(key):\n    return np.argsort(key)\n"
    )
    (tmp_path / "utils" / "depth_pc_util.py").write_text("import multiprocessing as mp\n")
    cuda, pool = torch.Tensor.cuda, multiprocessing.Pool
    key = np.zeros(64, np.uint64)
    with fc.release_environment(tmp_path, check=False) as mods:
        assert mods["util"].order(key).tolist() == list(range(64))  # stable
        assert mods["util"].pointops.knn_query is fc.knn_query
        t = torch.zeros(2)
        assert t.cuda() is t
        assert multiprocessing.Pool is fc.SerialPool
    assert torch.Tensor.cuda is cuda and multiprocessing.Pool is pool
    assert "pointops" not in sys.modules and "utils.util" not in sys.modules
    with fc.release_environment(tmp_path, argsort=None, check=False) as mods:
        assert mods["util"].np is np  # the release as shipped: numpy's own argsort


def _ari_by_pairs(a, b) -> float:
    """ARI from its definition over all pairs (Hubert & Arabie), a plain loop."""
    n = len(a)
    same_a = [[a[i] == a[j] for j in range(n)] for i in range(n)]
    same_b = [[b[i] == b[j] for j in range(n)] for i in range(n)]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    both = sum(same_a[i][j] and same_b[i][j] for i, j in pairs)
    in_a = sum(same_a[i][j] for i, j in pairs)
    in_b = sum(same_b[i][j] for i, j in pairs)
    expected = in_a * in_b / len(pairs)
    return (both - expected) / ((in_a + in_b) / 2 - expected)


def test_adjusted_rand_index_against_pair_counting():
    rng = np.random.default_rng(3)
    for _ in range(5):
        a, b = rng.integers(-1, 4, 30), rng.integers(-1, 3, 30)
        assert fc.adjusted_rand_index(a, b) == pytest.approx(_ari_by_pairs(a, b))
    assert fc.same_partition([0, 0, 1, -1], [7, 7, 2, 5])
    assert not fc.same_partition([0, 0, 1], [1, 2, 2])


def test_fidelity_common_doctests():
    assert doctest.testmod(fc).failed == 0


RELEASE = os.environ.get("OVMAP_RELEASE_OVMAP")


@pytest.mark.slow
@pytest.mark.skipif(
    not RELEASE,
    reason="OVMAP_RELEASE_OVMAP is not set (the path of a clone of teamROBI/OV-MAP)",
)
def test_release_labels_equal_ours_on_tiny(tmp_path):
    """The released OV-MAP's own code and ``experiment=ovmap_reference`` with the release's
    switches give the same final labels, ids included, on the ``tiny`` scene — and, with pose
    files holding their float32 values exactly, the same result at every stage."""
    out = tmp_path / "tiny.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "fidelity" / "ovmap_release.py"),
            *("--release", RELEASE, "--preset", "tiny", "--seed", "0", "--out", str(out)),
            "--exact-pose-text",
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads(out.read_text())
    e2e = record["end_to_end"]
    assert e2e["release_driver_equals_seg_pcd"] and e2e["ours_driver_equals_pipeline"]
    assert e2e["identical_ids"], proc.stdout
    final = next(r for r in record["rows"] if r["stage"] == "final labels")
    assert final["all_identical"]
    assert record["first_difference"] is None, proc.stdout
