"""``scripts/fidelity/sam3d_release.py``: its own pieces, and — given a clone of the released
SAM3D (Pointcept/SegmentAnything3D) in ``OVMAP_RELEASE_SAM3D`` — the release's labels against
``experiment=baseline_sam3d``'s.

The pieces need no clone: the mask PNGs read back the way the release's ``get_pcd`` reads them,
the environment that imports a release (on a fake one here) and undoes itself, the colour-size
stand-in, the per-frame cloud the stage driver rebuilds from ovmap's ops, and the comparisons.
Only the end-to-end test runs the release itself: fidelity is shown against the peer's own
behaviour, never against our reading of it.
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
import sam3d_release as sr  # noqa: E402

from ovmap.ops.sam3d import frame_clouds, renumber_groups, voxelize  # noqa: E402


def test_mask_png_reads_back_as_the_release_reads_it(tmp_path):
    """ovmap's labels (0 = none) → the release's saved PNG → ``np.array(Image.open(p),
    dtype=np.int16)`` (``get_pcd``'s read) gives ovmap's ids less one, renumbered."""
    rng = np.random.default_rng(0)
    labels = rng.choice([0, 3, 7, 300, 40000], size=(12, 16))
    ids = sr.release_mask_ids(labels)
    path = tmp_path / "scene" / "0.png"
    fc.write_release_mask_png(path, ids)
    back = np.array(Image.open(path), dtype=np.int16)
    expected = renumber_groups(torch.from_numpy(labels).long().reshape(-1) - 1).reshape(12, 16)
    assert back.dtype == np.int16
    assert back.tolist() == expected.tolist()
    assert (back == -1).tolist() == (labels == 0).tolist()


def test_release_mask_ids_without_masks():
    assert sr.release_mask_ids(np.zeros((2, 3), np.int64)).tolist() == [[-1] * 3] * 2


FAKE_UTIL = """
import numpy as np
import pointops

class Voxelize:
    def __call__(self, key):
        return np.argsort(key)
"""

FAKE_MAIN = """
import types
import torch
import pointops
from segment_anything import build_sam
from util import *
try:
    import cv2
except ImportError:
    cv2 = types.SimpleNamespace(resize=lambda img, size, *a, **k: ("resized", size))

def visualize_partition(coord, group_id, save_path):
    raise RuntimeError("the plot must not run")

def load(path):
    return torch.load(path)
"""


def _fake_release(root: Path) -> Path:
    root.mkdir()
    (root / "util.py").write_text(FAKE_UTIL)
    (root / "sam3d.py").write_text(FAKE_MAIN)
    return root


def test_environment_on_a_fake_release_and_undone(tmp_path):
    release = _fake_release(tmp_path / "release")
    cuda, load, path = torch.Tensor.cuda, torch.load, list(sys.path)
    names = ("util", "pointops", "segment_anything", sr.MAIN_NAME)
    before = {name: sys.modules.get(name) for name in names}  # segment_anything may be real
    trusted = tmp_path / "work"
    trusted.mkdir()
    torch.save({"coord": np.zeros((2, 3), np.float32)}, trusted / "scene.pth")
    with sr.sam3d_environment(release, fc.stable_argsort, trusted, (240, 320), check=False) as rel:
        assert rel.main.pointops.knn_query is fc.knn_query
        x = torch.zeros(2)
        assert x.cuda() is x
        keys = np.array([3, 1, 3, 1, 3, 1, 2] * 20)
        assert rel.util.Voxelize()(keys).tolist() == np.argsort(keys, kind="stable").tolist()
        assert isinstance(rel.main.cv2, sr.ColourAtDepthSize)
        assert rel.main.cv2._size == (320, 240)
        rel.main.visualize_partition(None, np.array([1, -1]), "x.ply")
        assert [p.tolist() for p in rel.partitions] == [[1, -1]]
        assert rel.main.load(trusted / "scene.pth")["coord"].shape == (2, 3)  # numpy inside
        with pytest.raises(fc.FidelityError, match="not available"):
            rel.main.build_sam()
    assert torch.Tensor.cuda is cuda and torch.load is load and sys.path == path
    for name in names:  # every module as it was before: absent, or the very same object
        assert sys.modules.get(name) is before[name]


def test_environment_as_shipped_keeps_numpy_and_scannet_size(tmp_path):
    release = _fake_release(tmp_path / "release")
    with sr.sam3d_environment(release, None, None, sr.SCANNET_DEPTH_SIZE, check=False) as rel:
        assert rel.util.np is np
        assert not isinstance(rel.main.cv2, sr.ColourAtDepthSize)


def test_environment_refuses_a_folder_that_is_not_the_release(tmp_path):
    with pytest.raises(fc.FidelityError, match=r"sam3d\.py"):
        with sr.sam3d_environment(tmp_path, check=False):
            pass


def test_unprojected_cloud_is_frame_clouds_before_voxelizing():
    """The stage driver's unvoxelized cloud, voxelized by ovmap's op, is ``frame_clouds``'."""
    rng = np.random.default_rng(1)
    depth = torch.from_numpy(rng.uniform(0.5, 3.0, (1, 24, 32)).astype(np.float32))
    depth[0, :3] = 0
    labels = torch.from_numpy(rng.integers(0, 4, (1, 24, 32)))
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    c2w = torch.eye(4)[None]
    c2w[0, :3, 3] = torch.tensor([0.3, -1.2, 0.7])
    xyz, group = sr.unprojected_cloud(depth, labels, K, c2w)
    assert xyz.dtype == np.float64 and len(xyz) == int((depth > 0).sum())
    keep = voxelize(torch.from_numpy(xyz), 0.05).numpy()
    op = frame_clouds(depth, labels, K, c2w, 0.05)
    assert np.array_equal(xyz[keep], op.coord.numpy())
    assert np.array_equal(group[keep], op.group.numpy())


def test_compare_clouds_and_labels():
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    a = (xyz, np.array([0, 0, -1]))
    assert sr.compare_clouds(a, a)["identical"] == "ids"
    assert sr.compare_clouds(a, (xyz, np.array([4, 4, -1])))["identical"] == "partition"
    assert sr.compare_clouds(a, (xyz, np.array([4, 4, 4])))["identical"] == "no"
    moved = sr.compare_clouds(a, (xyz + np.array([0, 0, 1e-3]), a[1]))
    assert moved["identical"] == "no" and moved["matched"] == 0
    c = sr.compare_labels(np.array([2, 2, -1, 5]), np.array([0, 0, -1, 1]))
    assert c["identical"] == "partition" and c["ari"] == 1.0 and c["differ_points"] == 3


def test_cell_flips_counts_points_across_a_voxel_face():
    a = (np.array([[0.05 - 1e-9, 0.2, 0.2], [0.3, 0.2, 0.2]]), np.zeros(2))
    b = (np.array([[0.05 + 1e-9, 0.2, 0.2], [0.3, 0.2, 0.2]]), np.zeros(2))
    assert sr.cell_flips(a, b, 0.05) == 1
    assert sr.cell_flips(a, a, 0.05) == 0
    assert sr.cell_flips(a, (b[0][:1], b[1][:1]), 0.05) is None


def test_parse_args_frame_stride_defaults():
    assert sr.parse_args(["--release", "x"]).frame_stride == 1
    assert sr.parse_args(["--release", "x", "--scannet-format", "s"]).frame_stride == 20
    assert sr.parse_args(["--release", "x", "--frame-stride", "5"]).frame_stride == 5


def test_sam3d_release_doctests():
    assert doctest.testmod(sr).failed == 0


RELEASE = os.environ.get("OVMAP_RELEASE_SAM3D")


@pytest.mark.slow
@pytest.mark.skipif(
    not RELEASE,
    reason="OVMAP_RELEASE_SAM3D is not set (the path of a clone of Pointcept/SegmentAnything3D)",
)
def test_release_labels_equal_ours_on_tiny(tmp_path):
    """The released SAM3D's own code and ``experiment=baseline_sam3d`` give the same final
    labels, ids included, on the ``tiny`` scene; the ensemble the same partition."""
    out = tmp_path / "tiny.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "fidelity" / "sam3d_release.py"),
            *("--release", RELEASE, "--preset", "tiny", "--seed", "0", "--ensemble"),
            *("--out", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    record = json.loads(out.read_text())
    assert record["same_frames"] and record["frames_ours"] == [str(t) for t in range(20)]
    rows = {r["stage"]: r for r in record["rows"]}
    assert rows["final labels (0.6 m transfer)"]["all_identical"], proc.stdout
    assert rows["superpoint ensemble"]["all_same_partition"], proc.stdout
    e2e = record["end_to_end"]
    assert e2e["release_renumbered_identical_ids"], proc.stdout
    assert e2e["release_driver_equals_seg_pcd"] and e2e["ours_driver_equals_pipeline"]
    assert e2e["ap"]["release"] == e2e["ap"]["ours"]
