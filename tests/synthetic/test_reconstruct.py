"""The reconstructed synthetic mesh (``mesh="reconstructed"``): fused from the frames, near the
true surfaces, without the surfaces no frame sees, touching objects joined, GT aggregated over
its segments, deterministic; the exact default unchanged; written in ScanNet's layout and mapped
end to end from there."""

import hashlib
import json
from typing import NamedTuple

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ovmap.config import CONF_DIR
from ovmap.data.scannet import ScanNetDataset
from ovmap.errors import InputError
from ovmap.ops.superpoints import segment_mesh
from ovmap.ops.tsdf import FusedMesh, fuse_tsdf_blocks
from ovmap.run import run
from ovmap.segment2d import write_masks2d
from ovmap.synthetic import (
    SensorArtefacts,
    SimulatedSegmenter,
    SyntheticDataset,
    SyntheticFrameSource,
    make_synthetic_layout,
    make_synthetic_scene,
    scannet_intrinsics,
)
from ovmap.synthetic import primitives as pr
from ovmap.synthetic.layout import FLOOR
from ovmap.synthetic.mesh import SyntheticMesh
from ovmap.synthetic.reconstruct import (
    DRIFT_DEG_PER_M,
    TRUNCATION,
    VOXEL,
    aggregate_segments,
    drift_poses,
    label_vertices,
    reconstruct_mesh,
)
from ovmap.testing import write_scannet_scene

FLOOR_ID = 3 * 1000 + 1
ON_FLOOR, FLOAT_A, FLOAT_B, APART = 5 * 1000 + 2, 5 * 1000 + 3, 5 * 1000 + 4, 5 * 1000 + 5
BOXES = {  # GT id: (lo, hi) metres; A and B touch along x = 1.5; C is 40 cm from both
    ON_FLOOR: ((0.4, 1.0, 0.0), (0.8, 1.4, 0.4)),
    FLOAT_A: ((1.2, 0.9, 0.8), (1.5, 1.2, 1.1)),
    FLOAT_B: ((1.5, 0.9, 0.8), (1.8, 1.2, 1.0)),
    APART: ((1.3, 1.6, 0.8), (1.6, 1.9, 1.0)),
}


def _closest_distance(vertices, faces, query) -> np.ndarray:
    """(Q,) metres from each query point to the nearest triangle (open3d's exact query)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.numpy()), o3d.core.Tensor(faces.numpy().astype(np.uint32))
    )
    q = np.ascontiguousarray(np.asarray(query, np.float32))
    hit = scene.compute_closest_points(o3d.core.Tensor(q))
    return np.linalg.norm(hit["points"].numpy() - q, axis=1)


def _components(num_vertices: int, faces: torch.Tensor) -> np.ndarray:
    """(N,) connected component of each vertex over the faces' edges."""
    f = faces.numpy()
    graph = coo_matrix(
        (np.ones(f.size), (f.reshape(-1), f[:, [1, 2, 0]].reshape(-1))),
        shape=(num_vertices, num_vertices),
    )
    return connected_components(graph, directed=False)[1]


def _look_at(eye, target) -> np.ndarray:
    """(4, 4) camera-to-world in OpenCV axes looking from ``eye`` at ``target`` (Z up)."""
    forward = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
    pose[:3, 3] = eye
    return pose


def _box_world() -> SyntheticMesh:
    """A 2.4 m floor, a box on it, two floating boxes that touch and one floating apart."""
    meshes = [(pr.grid_rect((0, 0, 0), (2.4, 0, 0), (0, 2.4, 0), 0.04), FLOOR_ID)]
    for gid, (lo, hi) in BOXES.items():
        skip = ("-z",) if lo[2] == 0 else ()
        meshes.append((pr.grid_box(lo, hi, 0.02, skip=skip), gid))
    offsets = np.cumsum([0] + [len(m.vertices) for m, _ in meshes])
    n, f = int(offsets[-1]), sum(len(m.faces) for m, _ in meshes)
    return SyntheticMesh(
        vertices=torch.from_numpy(np.concatenate([m.vertices for m, _ in meshes])).float(),
        faces=torch.from_numpy(np.concatenate([m.faces + o for (m, _), o in zip(meshes, offsets)])),
        colors=torch.full((n, 3), 160, dtype=torch.uint8),
        vertex_ids=torch.cat([torch.full((len(m.vertices),), g) for m, g in meshes]),
        face_ids=torch.cat([torch.full((len(m.faces),), g) for m, g in meshes]),
        face_reflective=torch.zeros(f, dtype=torch.bool),
        instances=torch.arange(1, 6),
    )


@pytest.fixture(scope="module")
def boxes():
    """The box world, 16 views from 1.6 m around it, clean of depth noise (other artefacts on),
    and its reconstruction."""
    exact = _box_world()
    yaw = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    poses = [
        _look_at((1.2 + 1.4 * np.cos(a), 1.2 + 1.4 * np.sin(a), 1.6), (1.2, 1.2, 0.5)) for a in yaw
    ]
    frames = SyntheticFrameSource(
        exact,
        torch.from_numpy(np.stack(poses)).float(),
        scannet_intrinsics(240, 320),
        (240, 320),
        SensorArtefacts(depth_noise=False),
        seed=0,
    )
    return exact, frames, reconstruct_mesh(exact, frames)


@pytest.fixture(scope="module")
def tiny():
    return make_synthetic_scene("tiny", seed=0, frames=8, mesh="reconstructed")


# ---------------------------------------------------------------- geometry


def test_box_world_vertices_lie_within_the_truncation_of_a_true_surface(boxes):
    """A vertex is interpolated between two voxels each within the truncation of the depth:
    with noise-free depth it lies within the truncation (plus half a voxel) of a true face."""
    exact, _, rec = boxes
    assert rec.vertices.shape[0] > 1000
    d = _closest_distance(exact.vertices, exact.faces, rec.vertices)
    assert d.max() <= TRUNCATION + VOXEL / 2
    assert np.median(d) < 0.005


def test_tiny_vertices_lie_within_the_truncation_of_a_true_surface(tiny):
    """With the sensor's noise (σ 2.4 cm at 4 m) a few vertices stray a little further."""
    d = _closest_distance(tiny.frames.mesh.vertices, tiny.frames.mesh.faces, tiny.points)
    assert np.quantile(d, 0.999) <= TRUNCATION and np.median(d) < 0.01
    assert d.max() <= 2 * TRUNCATION


def test_tiny_noise_free_vertices_lie_within_the_truncation():
    scene = make_synthetic_scene(
        "tiny", 0, SensorArtefacts(depth_noise=False), mesh="reconstructed", frames=8
    )
    exact = scene.frames.mesh
    assert _closest_distance(exact.vertices, exact.faces, scene.points).max() <= (
        TRUNCATION + VOXEL / 2
    )


def _inside(points: np.ndarray, lo, hi, margin: float) -> np.ndarray:
    """(N,) bool: the point's (x, y) lies in the box footprint shrunk by ``margin``."""
    return (
        (points[:, 0] > lo[0] + margin)
        & (points[:, 0] < hi[0] - margin)
        & (points[:, 1] > lo[1] + margin)
        & (points[:, 1] < hi[1] - margin)
    )


def test_box_world_surfaces_no_frame_sees_are_absent(boxes):
    """The floor under the box on it and the floating box's underside exist in the exact mesh
    and not in the reconstruction (no camera is below 1.6 m)."""
    exact, _, rec = boxes
    ev, rv = exact.vertices.numpy(), rec.vertices.numpy()
    margin = TRUNCATION + VOXEL
    (lo, hi) = BOXES[ON_FLOOR]
    under = _inside(ev, lo, hi, margin) & (ev[:, 2] < 0.01)
    assert under.sum() > 10  # the exact floor runs under the box
    assert not (_inside(rv, lo, hi, margin) & (rv[:, 2] < hi[2] - margin)).any()
    (lo, hi) = BOXES[FLOAT_A]
    bottom = (exact.vertex_ids.numpy() == FLOAT_A) & (ev[:, 2] < lo[2] + 1e-6)
    assert (_inside(ev, lo, hi, margin) & bottom).sum() > 10
    band = (rv[:, 2] > lo[2] - margin) & (rv[:, 2] < hi[2] - margin)  # the floor below is seen
    assert not (_inside(rv, lo, hi, margin) & band).any()
    top = _inside(rv, lo, hi, margin) & (np.abs(rv[:, 2] - hi[2]) < 0.01)
    assert top.sum() > 10  # its top was seen


def test_tiny_floor_under_furniture_is_absent(tiny):
    """The floor under a piece of furniture standing on it (tiny s0: the tv stand's base) is in
    the exact mesh and not in the reconstruction."""
    layout = make_synthetic_layout("tiny", seed=0)
    ev, rv = tiny.frames.mesh.vertices.numpy(), tiny.points.numpy()
    floor = tiny.frames.mesh.vertex_ids.numpy() // 1000 == 3
    margin = TRUNCATION + VOXEL
    checked = 0
    for obj in layout.objects:
        if obj.support != FLOOR:
            continue
        for part in obj.spec.parts:
            size = np.subtract(part.hi, part.lo)
            if part.kind != "box" or part.lo[2] > 1e-6 or min(size[:2]) < 0.25 or size[2] < 0.2:
                continue  # a solid block standing on the floor (not a shelf's bottom board)

            def local(points, obj=obj):
                c, s = np.cos(obj.yaw), np.sin(obj.yaw)
                xy = (points[:, :2] - obj.position[:2]) @ np.array([[c, -s], [s, c]])
                return np.concatenate([xy, points[:, 2:]], 1)

            below = 0.05
            assert (_inside(local(ev), part.lo, part.hi, margin) & floor).sum() > 10
            hidden = _inside(local(rv), part.lo, part.hi, margin) & (rv[:, 2] < below)
            assert not hidden.any(), (obj.spec.name, int(hidden.sum()))
            checked += 1
    assert checked >= 1


def test_touching_boxes_share_one_connected_component(boxes):
    exact, _, rec = boxes
    comp = _components(rec.vertices.shape[0], rec.faces)
    ids = rec.provisional_ids.numpy()
    of = {gid: set(comp[ids == gid].tolist()) for gid in BOXES}
    main = max(of[FLOAT_A], key=lambda c: int((comp[ids == FLOAT_A] == c).sum()))
    assert main in of[FLOAT_B]  # the two touching boxes: one surface
    assert main not in of[APART]  # the box 40 cm away: its own
    exact_comp = _components(exact.vertices.shape[0], exact.faces)
    ex_ids = exact.vertex_ids.numpy()
    assert not set(exact_comp[ex_ids == FLOAT_A]) & set(exact_comp[ex_ids == FLOAT_B])
    floor = max(set(comp[ids == FLOOR_ID]), key=lambda c: int((comp == c).sum()))
    assert floor in of[ON_FLOOR]  # a box on the floor joins the floor


def test_vertex_spacing_and_colours_are_scannet_like(tiny):
    p, f = tiny.points, tiny.faces
    edges = (p[f[:, 0]] - p[f[:, 1]]).norm(dim=1)
    assert 0.6 * VOXEL < float(edges.median()) < 1.4 * VOXEL
    assert tiny.colors.dtype == torch.uint8 and float(tiny.colors.float().std()) > 10


# ---------------------------------------------------------------- GT


def _one_id_per_segment(segments: torch.Tensor, ids: torch.Tensor) -> bool:
    _, seg = torch.unique(segments, return_inverse=True)
    per = torch.unique(torch.stack([seg, ids], 1), dim=0)
    return per.shape[0] == int(seg.max()) + 1


def test_gt_follows_segments(tiny, boxes):
    assert tiny.superpoints is not None
    assert torch.equal(tiny.superpoints, segment_mesh(tiny.points, tiny.faces, 0.01, 20))
    assert _one_id_per_segment(tiny.superpoints, tiny.gt.instance_ids)
    rec = boxes[2]
    assert _one_id_per_segment(rec.segments, rec.vertex_ids)
    agree = (rec.vertex_ids == rec.provisional_ids).double().mean()
    assert agree > 0.9  # the aggregation moves only boundary vertices


def test_gt_keeps_the_encoding_and_the_objects(tiny):
    exact_ids = set(tiny.frames.mesh.vertex_ids.unique().tolist())
    ids = set(tiny.gt.instance_ids.unique().tolist())
    assert ids - {0} <= exact_ids
    assert len(ids - {0}) >= 0.8 * len(exact_ids)
    exact = make_synthetic_scene("tiny", seed=0, frames=8).meta["objects"]
    for k, entry in tiny.meta["objects"].items():
        assert entry["num_vertices"] == int((tiny.gt.instance_ids == entry["gt_id"]).sum())
        assert entry["gt_id"] % 1000 == k
        assert entry["bbox"] == exact[k]["bbox"]  # the true extent, as the frames show it
    assert tiny.meta["mesh"] == "reconstructed"
    assert tiny.meta["reconstruction"]["voxel"] == VOXEL


def test_aggregate_segments_matches_a_loop():
    """Oracle: per segment, count ids in a dict and take the most frequent (ties: larger id)."""
    gen = torch.Generator().manual_seed(0)
    segments = torch.randint(0, 40, (500,), generator=gen) * 7
    ids = torch.randint(0, 5, (500,), generator=gen) * 1000 + 1
    ids[torch.rand(500, generator=gen) < 0.2] = 0
    want = torch.empty_like(ids)
    for s in segments.unique().tolist():
        rows = segments == s
        counts = {}
        for v in ids[rows].tolist():
            counts[v] = counts.get(v, 0) + 1
        want[rows] = max(counts, key=lambda v: (counts[v], v))
    assert torch.equal(aggregate_segments(segments, ids), want)
    with pytest.raises(InputError, match="segments and ids"):
        aggregate_segments(segments, ids[:3])


def test_label_vertices_matches_brute_force(boxes):
    """Oracle: the nearest of densely sampled exact-surface points (the exact mesh's vertices
    at 2 cm), far points unannotated."""
    exact, _, rec = boxes
    got = label_vertices(rec.vertices, exact, 0.03)
    d = torch.cdist(rec.vertices[::50], exact.vertices)  # (Q, N)
    nearest = exact.vertex_ids[d.argmin(1)]
    close = d.min(1).values < 0.01  # well inside the tolerance and clear of other objects
    assert (got[::50][close] == nearest[close]).double().mean() > 0.98
    far = label_vertices(torch.tensor([[1.2, 1.2, 3.0]]), exact, 0.03)
    assert far.tolist() == [0]


# ---------------------------------------------------------------- drift


def test_drift_is_smooth_bounded_and_starts_at_zero(tiny):
    poses = tiny.frames.poses()
    drifted = drift_poses(poses, 0.02, np.random.default_rng(1))
    shift = (drifted[:, :3, 3] - poses[:, :3, 3]).norm(dim=1)
    assert float(shift[0]) == 0 and float(shift.max()) == pytest.approx(0.02, abs=1e-6)
    rel = drifted[:, :3, :3] @ poses[:, :3, :3].transpose(1, 2)
    angle = torch.rad2deg(
        torch.arccos(((rel.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1))
    )
    assert float(angle.max()) == pytest.approx(0.02 * DRIFT_DEG_PER_M, abs=0.01)
    assert float((drifted[1:, :3, 3] - drifted[:-1, :3, 3] - poses[1:, :3, 3] + poses[:-1, :3, 3])
                 .norm(dim=1).max()) < 0.02  # fmt: skip
    assert torch.equal(drift_poses(poses, 0.0, np.random.default_rng(1)), poses)
    with pytest.raises(InputError, match="drift"):
        drift_poses(poses, -1.0, np.random.default_rng(1))


def test_a_drifted_reconstruction_stays_within_its_tolerance():
    scene = make_synthetic_scene("tiny", 0, mesh="reconstructed", frames=8, fuse_drift=0.03)
    plain = make_synthetic_scene("tiny", 0, mesh="reconstructed", frames=8)
    assert not torch.equal(scene.points[:100], plain.points[:100])
    exact = scene.frames.mesh
    d = _closest_distance(exact.vertices, exact.faces, scene.points)
    assert np.quantile(d, 0.99) <= scene.meta["reconstruction"]["label_tolerance"]
    assert float((scene.gt.instance_ids == 0).double().mean()) < 0.01
    assert torch.equal(scene.frames.poses(), plain.frames.poses())  # frames keep true poses


# ---------------------------------------------------------------- determinism, options


def test_same_seed_same_reconstruction(tiny):
    again = make_synthetic_scene("tiny", seed=0, frames=8, mesh="reconstructed")
    for a, b in [
        (tiny.points, again.points),
        (tiny.faces, again.faces),
        (tiny.colors, again.colors),
        (tiny.gt.instance_ids, again.gt.instance_ids),
        (tiny.superpoints, again.superpoints),
    ]:
        assert torch.equal(a, b)
    other = make_synthetic_scene("tiny", seed=1, frames=8, mesh="reconstructed")
    assert other.points.shape != tiny.points.shape or not torch.equal(other.points, tiny.points)


def test_the_exact_default_scene_is_unchanged():
    """The digest of the default scene's mesh and GT as generated before ``mesh`` existed
    (numpy on x86-64; a numpy whose float kernels round differently would change it)."""
    scene = make_synthetic_scene("default", seed=0)
    digest = hashlib.sha256()
    for t in (scene.points, scene.colors, scene.faces, scene.gt.instance_ids):
        digest.update(t.contiguous().numpy().tobytes())
    assert digest.hexdigest() == "3190ca179dbf012a013d7fec16136b7d10714ed57716556def551d79c6697cdd"
    assert scene.superpoints is None and "mesh" not in scene.meta


def test_frames_are_rendered_from_the_exact_mesh(tiny):
    exact = make_synthetic_scene("tiny", seed=0, frames=8)
    assert torch.equal(tiny.frames[3].depth, exact.frames[3].depth)
    assert tiny.frames.mesh.vertices.shape == exact.points.shape


def test_mesh_option_is_checked_and_reaches_the_dataset():
    with pytest.raises(InputError, match="exact, reconstructed"):
        make_synthetic_scene("tiny", 0, mesh="fused")
    with pytest.raises(InputError, match="exact, reconstructed"):
        SyntheticDataset("tiny", mesh="fused")
    with pytest.raises(InputError, match="fuse_drift"):
        make_synthetic_scene("tiny", 0, fuse_drift=0.5)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["dataset.preset=tiny", "dataset.mesh=reconstructed"])
    from hydra.utils import instantiate

    dataset = instantiate(cfg.dataset)
    assert dataset.mesh == "reconstructed"


# ---------------------------------------------------------------- fusion op


class PlainFrame(NamedTuple):
    rgb: torch.Tensor
    depth: torch.Tensor
    K: torch.Tensor
    rgb_K: torch.Tensor | None
    cam_to_world: torch.Tensor


def test_fuse_tsdf_blocks_is_order_canonical():
    """Two frames of a tilted plane fused with a roomy and a tiny (growing) block map: the same
    arrays, vertices in (x, y, z) order; bad sizes and no surface are ``InputError``s."""
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    depth = 1.0 + 0.01 * torch.arange(32.0).expand(24, 32)  # (24, 32) a plane turned about y
    rgb = torch.full((24, 32, 3), 100, dtype=torch.uint8)
    frames = []
    for x in (0.0, 0.02):
        pose = torch.eye(4)
        pose[0, 3] = x
        frames.append(PlainFrame(rgb, depth, K, None, pose))
    a = fuse_tsdf_blocks(frames, 0.02, 0.06, 3.0)
    b = fuse_tsdf_blocks(frames, 0.02, 0.06, 3.0, block_count=8)  # the map must grow
    assert isinstance(a, FusedMesh) and all(torch.equal(x, y) for x, y in zip(a, b))
    assert (a.colors.int() - 100).abs().max() <= 1
    order = np.lexsort(a.points.numpy().T[::-1])
    assert np.array_equal(order, np.arange(a.points.shape[0]))
    with pytest.raises(InputError, match="voxel must be <= its trunc"):
        fuse_tsdf_blocks(frames, 0.05, 0.02, 3.0)
    blank = frames[0]._replace(depth=torch.zeros(24, 32))
    with pytest.raises(InputError, match="no surface"):
        fuse_tsdf_blocks([blank], 0.02, 0.06, 3.0)


# ---------------------------------------------------------------- ScanNet layout, end to end


@pytest.fixture(scope="module")
def written(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet")
    folder = write_scannet_scene(tiny, root)
    return root, folder


def test_scannet_writer_writes_the_reconstruction_and_its_segments(tiny, written):
    root, folder = written
    back = ScanNetDataset(str(root), frame_stride=1).load_scene(tiny.name)
    assert torch.equal(back.points, tiny.points) and torch.equal(back.faces, tiny.faces)
    assert torch.equal(back.colors, tiny.colors)
    assert torch.equal(back.superpoints, tiny.superpoints)  # the segments GT was aggregated from
    assert torch.equal(back.gt.instance_ids, tiny.gt.instance_ids)  # every vertex, exactly
    segs = json.loads(next(folder.glob("*.segs.json")).read_text())
    assert segs["params"]["kThresh"] == "0.01" and segs["params"]["segMinVerts"] == "20"


def test_ovmap_runs_on_the_written_reconstruction(tiny, written, tmp_path):
    root, folder = written
    segmenter = SimulatedSegmenter(noise=0.0)
    for i in range(len(tiny.frames)):
        frame = tiny.frames[i]
        write_masks2d(folder / "masks2d", str(frame.index), segmenter(frame))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            [
                "experiment=ovmap_paper",
                "dataset=scannet",
                f"dataset.root={root}",
                f"dataset.scenes=[{tiny.name}]",
                "dataset.split=null",
                "dataset.frame_stride=1",
                "segmenter=precomputed",
                "pictures=false",
                f"cache_dir={tmp_path / 'cache'}",
            ],
        )
    ap = run(cfg, tmp_path / "run")
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["ap"] == pytest.approx(ap)
    assert metrics["ap50"] > 0.3, metrics  # perfect masks on 8 frames of a reconstruction


def test_upscaled_colour_keeps_what_the_consistent_masks_and_the_writer_need(tiny):
    """``ovmap.testing.upscale_color`` (ScanNet's 2x colour for the quality suite) keeps the
    scene's meta (the consistent error model reads the layout from it) and its superpoints
    (the reconstruction's segments, which the ScanNet writer writes as segs.json)."""
    from ovmap.synthetic import SimulatedSegmenter
    from ovmap.testing import upscale_color

    big = upscale_color(tiny, 2)
    assert big.meta == tiny.meta and torch.equal(big.superpoints, tiny.superpoints)
    assert big.frames[0].rgb.shape[:2] == tuple(2 * s for s in tiny.frames[0].rgb.shape[:2])
    segmenter = SimulatedSegmenter(errors="consistent")
    segmenter.prepare(big)
    assert segmenter(big.frames[0]).scores.numel() > 0
