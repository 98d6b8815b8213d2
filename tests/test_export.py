"""Exports of an InstanceMap: ScanNet benchmark files read back and scored, PLY read back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eval import evaluate
from eval.api import EvalScene
from eval.io import read_mask_txt, read_prediction_list
from ovmap.errors import InputError
from ovmap.export import export_benchmark, export_ply
from ovmap.map import InstanceMap
from ovmap.viz import instance_palette

# Two objects (ScanNet200 classes 5 and 7) on an unannotated floor, 100 vertices each: the
# protocol ignores GT instances under 100 vertices. The PLY tests use the first 12 vertices.
GT = np.repeat(np.array([0, 5001, 7001], dtype=np.int64), 100)


def gt_map(name: str = "scene0000_00", n: int = GT.shape[0]) -> InstanceMap:
    """The map equal to GT; with n = 12, four points of each of none, instance 0, instance 1."""
    step = n // 3
    point_instance = torch.full((n,), -1, dtype=torch.int64)
    point_instance[step : 2 * step] = 0
    point_instance[2 * step :] = 1
    return InstanceMap(
        scene_name=name,
        points=torch.arange(3 * n, dtype=torch.float32).view(n, 3) / 10,
        colors=torch.full((n, 3), 50, dtype=torch.uint8),
        point_instance=point_instance,
        scores=torch.tensor([0.25, 0.75]),
    )


def read_ply(path):
    """A naive reader of the PLY layout export_ply writes: header lines, then packed records."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    counts = {
        line.split()[1]: int(line.split()[2]) for line in header if line.startswith("element")
    }
    vertex_dtype = np.dtype([("xyz", "<f4", (3,)), ("rgb", "u1", (3,)), ("instance", "<i4")])
    vertices = np.frombuffer(data, vertex_dtype, counts["vertex"], offset=end)
    offset = end + vertices.nbytes
    faces = None
    if "face" in counts:
        face_dtype = np.dtype([("count", "u1"), ("vertex", "<i4", (3,))])
        faces = np.frombuffer(data, face_dtype, counts["face"], offset=offset)
        offset += faces.nbytes
    assert offset == len(data)
    return header, vertices, faces


def test_benchmark_round_trip_scores_ap_one(tmp_path):
    imap = gt_map()
    list_path = export_benchmark(imap, tmp_path, label_ids=torch.tensor([5, 7]))
    assert list_path == tmp_path / "scene0000_00.txt"
    entries = read_prediction_list(list_path)
    assert [e.mask_path.name for e in entries] == ["scene0000_00_000.txt", "scene0000_00_001.txt"]
    assert [e.label_id for e in entries] == [5, 7]
    assert [e.score for e in entries] == [0.25, 0.75]
    masks = np.stack([read_mask_txt(e.mask_path, GT.shape[0]) for e in entries])
    assert np.array_equal(masks, imap.masks().numpy())
    labels = np.array([e.label_id for e in entries])
    scores = np.array([e.score for e in entries])
    scene = EvalScene("scene0000_00", GT, masks, labels, scores)
    assert evaluate([scene], "scannet200").summary()["ap"] == 1.0
    assert evaluate([scene], "class_agnostic").summary()["ap"] == 1.0


def test_benchmark_defaults_label_zero_and_uniform_scores(tmp_path):
    entries = read_prediction_list(export_benchmark(gt_map(), tmp_path, uniform_scores=True))
    assert [(e.label_id, e.score) for e in entries] == [(0, 1.0), (0, 1.0)]
    masks = np.stack([read_mask_txt(e.mask_path, GT.shape[0]) for e in entries])
    scene = EvalScene("scene0000_00", GT, masks, np.zeros(2, dtype=np.int64), np.ones(2))
    assert evaluate([scene], "class_agnostic").summary()["ap"] == 1.0  # labels ignored


def test_benchmark_errors(tmp_path):
    with pytest.raises(InputError, match=r"label_ids must have shape \(2\)"):
        export_benchmark(gt_map(), tmp_path, label_ids=torch.tensor([5]))
    with pytest.raises(InputError, match="label_ids must be"):
        export_benchmark(gt_map(), tmp_path, label_ids=torch.tensor([5.0, 7.0]))
    with pytest.raises(InputError, match="scene name"):
        export_benchmark(gt_map("bad name"), tmp_path)


def test_ply_mesh_read_back(tmp_path):
    imap = gt_map(n=12)
    faces = torch.tensor([[0, 1, 2], [4, 5, 6], [8, 9, 10]])
    path = export_ply(imap, tmp_path / "out" / "scene.ply", faces=faces)
    header, vertices, read_faces = read_ply(path)
    assert "format binary_little_endian 1.0" in header
    assert vertices.shape == (12,) and read_faces.shape == (3,)
    assert np.array_equal(vertices["xyz"], imap.points.numpy())
    assert np.array_equal(vertices["instance"], imap.point_instance.numpy())
    expected = instance_palette(imap.point_instance).numpy()
    assert np.array_equal(vertices["rgb"], expected)
    assert (vertices["rgb"][:4] == 200).all()  # unassigned: grey
    assert (read_faces["count"] == 3).all() and np.array_equal(read_faces["vertex"], faces.numpy())


def test_ply_read_by_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    imap = gt_map(n=12)
    faces = torch.tensor([[0, 1, 2], [4, 5, 6], [8, 9, 10]])
    mesh = o3d.io.read_triangle_mesh(str(export_ply(imap, tmp_path / "m.ply", faces=faces)))
    assert len(mesh.vertices) == 12 and len(mesh.triangles) == 3
    assert np.allclose(np.asarray(mesh.vertices), imap.points.numpy())
    colours = np.round(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8)
    assert np.array_equal(colours, instance_palette(imap.point_instance).numpy())
    cloud = o3d.io.read_point_cloud(str(export_ply(imap, tmp_path / "c.ply", colors="rgb")))
    assert len(cloud.points) == 12
    assert np.allclose(np.asarray(cloud.colors), 50 / 255)


def test_ply_cloud_and_errors(tmp_path):
    header, vertices, faces = read_ply(export_ply(gt_map(n=12), tmp_path / "c.ply"))
    assert faces is None and vertices.shape == (12,)
    assert not any(line.startswith("element face") for line in header)
    with pytest.raises(InputError, match=r"\.ply"):
        export_ply(gt_map(), tmp_path / "c.obj")
    with pytest.raises(InputError, match="colors"):
        export_ply(gt_map(), tmp_path / "c.ply", colors="depth")
    with pytest.raises(InputError, match="faces index outside"):
        export_ply(gt_map(n=12), tmp_path / "c.ply", faces=torch.tensor([[0, 1, 12]]))
