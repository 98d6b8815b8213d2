"""End-to-end tests of the ``ovmap-superpoints`` command on PLY files written by open3d."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ovmap.data.segs import read_segs_json
from ovmap.ops.superpoints import segment_mesh
from ovmap.superpoints_cli import main

o3d = pytest.importorskip("open3d")

REPO = Path(__file__).resolve().parents[1]


def _wavy_mesh(n=20):
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = 0.2 * np.sin(5 * x) * np.cos(4 * y) + 0.3 * (x > 0.5) * (x - 0.5)
    points = np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return points, faces


def _write_ply(path: Path, points, faces=None) -> Path:
    if faces is None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        assert o3d.io.write_point_cloud(str(path), cloud)
    else:
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(points.astype(np.float64)),
            o3d.utility.Vector3iVector(faces.astype(np.int32)),
        )
        assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def test_cli_writes_scannet_named_segs_json(tmp_path, capsys):
    points, faces = _wavy_mesh()
    mesh = _write_ply(tmp_path / "scene0007_01_vh_clean_2.ply", points, faces)
    assert main([str(mesh), "--k-thresh", "0.01", "--seg-min-verts", "5"]) == 0
    out = tmp_path / "scene0007_01_vh_clean_2.0.010000.segs.json"
    data = json.loads(out.read_text())
    assert data["sceneId"] == "scene0007_01"
    assert data["params"]["kThresh"] == "0.01" and data["params"]["segMinVerts"] == "5"
    expected = segment_mesh(torch.from_numpy(points), torch.from_numpy(faces), 0.01, 5)
    assert read_segs_json(out, num_points=points.shape[0]).tolist() == expected.tolist()
    captured = capsys.readouterr()
    segments = len(set(expected.tolist()))
    assert segments > 1 and f"{segments} segments" in captured.out and " s " in captured.out
    assert captured.err == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mesh.name, out.name])


def test_cli_out_and_default_k(tmp_path, capsys):
    points, faces = _wavy_mesh(8)
    mesh = _write_ply(tmp_path / "room.ply", points, faces)
    out = tmp_path / "deep" / "room.segs.json"
    assert main([str(mesh), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["sceneId"] == "room" and data["params"]["kThresh"] == "0.05"
    assert not (tmp_path / "room.0.050000.segs.json").exists()
    capsys.readouterr()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d / "missing.ply", "missing.ply: mesh file not found"),
        (lambda d: _write_ply(d / "cloud.ply", _wavy_mesh(5)[0]), "cloud.ply has no faces"),
        (lambda d: (d / "junk.ply").write_text("not a ply") and d / "junk.ply", "no vertices"),
    ],
)
def test_cli_input_errors(tmp_path, capsys, make, message):
    assert main([str(make(tmp_path))]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("ovmap-superpoints: error: ") and message in captured.err
    assert "Traceback" not in captured.err and captured.out == ""


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--k-thresh", "-1"], "--k-thresh must be a finite number >= 0"),
        (["--k-thresh", "nan"], "--k-thresh must be a finite number >= 0"),
        (["--seg-min-verts", "-2"], "--seg-min-verts must be >= 0"),
        (["--seg-min-verts", "x"], "invalid int value"),
    ],
)
def test_cli_bad_options(tmp_path, capsys, args, message):
    points, faces = _wavy_mesh(5)
    mesh = _write_ply(tmp_path / "m.ply", points, faces)
    assert main([str(mesh), *args]) == 2
    err = capsys.readouterr().err
    assert "ovmap-superpoints: error: " in err and message in err


def test_cli_usage(capsys):
    assert main([]) == 2
    assert "the following arguments are required: mesh" in capsys.readouterr().err
    assert main(["--help"]) == 0
    assert "--seg-min-verts" in capsys.readouterr().out


def test_cli_as_a_process_exits_2_without_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ovmap.superpoints_cli", str(tmp_path / "none.ply")],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        == f"ovmap-superpoints: error: {tmp_path / 'none.ply'}: mesh file not found"
    )


@pytest.mark.parametrize("how", ["same", "dotdot", "symlink"])
def test_cli_refuses_out_that_is_the_mesh(tmp_path, capsys, bad_input_matrix, how):
    row = f"superpoints-out-is-the-mesh-{how}"
    bad_input_matrix.attempted(row)
    points, faces = _wavy_mesh(5)
    mesh = _write_ply(tmp_path / "room.ply", points, faces)
    if how == "same":
        out = str(mesh)
    elif how == "dotdot":
        (tmp_path / "sub").mkdir()
        out = str(tmp_path / "sub" / ".." / "room.ply")
    else:
        out = str(tmp_path / "room.segs.json")
        Path(out).symlink_to(mesh)
    before = mesh.read_bytes()
    assert main([str(mesh), "--out", out]) == 2
    captured = capsys.readouterr()
    assert captured.err == (
        f"ovmap-superpoints: error: --out {out} is the input mesh {mesh}; choose another path\n"
    )
    assert captured.out == "" and mesh.read_bytes() == before
    bad_input_matrix.passed(row, "clear")


def test_cli_tie_order(tmp_path, capsys):
    n = 8
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    z = np.random.default_rng(8).integers(
        0, 2, n * n
    )  # a terraced floor: many exactly tied edge weights
    points = np.stack([i.reshape(-1), j.reshape(-1), z], 1).astype(np.float32) * np.float32(0.02)
    c = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).reshape(-1)  # cell corners
    faces = np.concatenate([np.stack([c, c + n, c + 1], 1), np.stack([c + 1, c + n, c + n + 1], 1)])
    mesh = _write_ply(tmp_path / "terraced.ply", points, faces)
    segs = {}
    for tie_order in ("stable", "std_sort"):
        out = tmp_path / f"{tie_order}.segs.json"
        args = [str(mesh), "--seg-min-verts", "3", "--tie-order", tie_order, "--out", str(out)]
        assert main(args) == 0
        segs[tie_order] = read_segs_json(out, num_points=n * n).tolist()
        expected = segment_mesh(
            torch.from_numpy(points), torch.from_numpy(faces), 0.05, 3, tie_order=tie_order
        )
        assert segs[tie_order] == expected.tolist()
    assert segs["stable"] != segs["std_sort"]
    assert main([str(mesh), "--tie-order", "sorted"]) == 2
    assert "invalid choice: 'sorted'" in capsys.readouterr().err
