"""ovmap beside the released OV-MAP code (teamROBI/OV-MAP), on the same scene, stage by stage.

Give it your clone of the release and a scene; it writes the scene in the release's own layout,
runs the release's own functions imported from the clone (``ovmap.py``'s ``seg_pcd`` end to
end, and its steps one by one), runs ovmap's ``experiment=ovmap_reference`` on the same files
(its ops one by one, and the pipeline end to end), and prints where the two agree:

    per-frame unprojected clouds → voxelized → kNN-20 smoothed labels → cluster filter →
    3 cm attach to the scene points → every level of the merge tree → dominant voting →
    kNN-80 + small-instance removal → final labels, then both class-agnostic APs.

The scene is a synthetic one (``--preset tiny|default --seed N --mesh --errors``: written in
ScanNet's layout with simulated CropFormer-like masks as precomputed PNG + JSON scores, as
``experiments/calibrate_masks.py`` writes them) or a ScanNet-layout scene folder you have
(``--scannet-format PATH``: ``<root>/scans/<scene>`` with ``masks2d/<frame>.png`` + ``.json``,
as ``dataset=scannet segmenter=precomputed`` reads it). The release reads the same frames'
files, the same masks (as its CropFormer export: ids by ascending score, masks scoring
>= ``--min-score``), the scene points and a mesh segmentation: by default ovmap's own
Felzenszwalb segments (what ours votes on), or with ``--segmentator PATH`` the segments of
your compiled ScanNet Segmentator binary.

What the release needs and this machine lacks is replaced by exact CPU equivalents
(``fidelity_common.release_environment``): ``pointops.knn_query`` (its CUDA kernel's float32
arithmetic and tie order), ``Tensor.cuda`` (a no-op), ``multiprocessing.Pool`` (serial, same
order), ``segment_anything`` (only imported). The release's voxelizer picks its representative
after an unstable ``np.argsort``; it is made stable here (the first pixel, ovmap's pick);
``--as-shipped R`` also runs the release end to end with numpy's own sort and R - 1 random tie
orders, to show the release's own spread.

    PYTHONPATH=/tmp/release-deps .venv/bin/python scripts/fidelity/ovmap_release.py \\
        --release /path/to/OV-MAP --preset tiny --seed 0 --out fidelity_tiny.json
    ... --preset default --depth sup --as-shipped 3
    ... --scannet-format /data/scannet/scans/scene0011_00 --frame-stride 10

The release needs cv2, sklearn, open3d, scipy, numba, PIL, tqdm, imageio; the script says what
to pip install when one is missing (nothing is installed into ovmap's environment).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import os
import shutil
import sys
import tempfile
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import fidelity_common  # noqa: E402
from fidelity_common import (  # noqa: E402
    FidelityError,
    adjusted_rand_index,
    check_release_modules,
    import_release_module,
    match_points,
    random_tie_argsort,
    release_environment,
    release_mask_ids,
    same_partition,
    stable_argsort,
    tree_levels,
    write_release_mask_png,
    write_release_scene,
)

DEPTHS = {"raw": "raw_depth", "sup": "sup_depth"}
"""``--depth`` → the release's ``--depth_type``."""

RELEASE_SWITCHES = {
    "raw": [
        "segmenter.border_frac=0.02",
        "segmenter.id_order=ascending",
        "lift.mask_filter.fraction_scope=frame",
        "lift.precision=float64",
        "lift.depth_scale=1000",
        "lift.voxel_order=hash",
        "superpoints.tie_order=std_sort",
        "depth=raw",
    ],
    "sup": [
        "depth=supplemented",
        "segmenter.border_frac=0.02",
        "segmenter.id_order=ascending",
        "lift.mask_filter.fraction_scope=frame",
        "lift.precision=float64",
        "lift.depth_scale=1000",
        "lift.voxel_order=hash",
        "superpoints.tie_order=std_sort",
        "depth.source=release_cloud",
        "depth.round_mm=true",
        "depth.cloud_depth_scale=1000",
    ],
}
"""ovmap's switches (docs/fidelity.md) to the released behaviour, on top of
``experiment=ovmap_reference``; a switch this checkout does not have is left out and reported."""

ATTACH_RADIUS = 0.03  # seg_pcd's "dis > 0.03"
FINAL_RADIUS = 0.6  # seg_pcd's "dis > 0.6"


# ------------------------------------------------------------------ the scene both read
@dataclass
class Source:
    """A ScanNet-layout scene folder with precomputed masks (what both sides read)."""

    root: Path  # the dataset root (<root>/scans/<name>)
    name: str
    folder: Path
    masks_folder: str
    frame_stride: int
    built: dict = field(default_factory=dict)


def build_source(args, work: Path) -> Source:
    """The synthetic scene written in ScanNet's layout with its simulated masks (the writers
    of ``experiments/calibrate_masks.py``), or the user's ScanNet-format scene folder."""
    if args.scannet_format is not None:
        folder = Path(args.scannet_format).resolve()
        if not (folder / args.masks_folder).is_dir():
            raise FidelityError(f"{folder} has no {args.masks_folder}/ of precomputed masks")
        return Source(
            folder.parents[1], folder.name, folder, args.masks_folder, args.frame_stride or 10
        )
    from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
    from ovmap.testing.writers import write_scannet_scene, write_scene_masks

    t0 = time.perf_counter()
    scene = make_synthetic_scene(args.preset, seed=args.seed, mesh=args.mesh)
    root = work / "scannet"
    folder = write_scannet_scene(scene, root, stride_written=1)
    write_scene_masks(scene, folder, SimulatedSegmenter(errors=args.errors), 1, "masks2d")
    if args.exact_pose_text:
        for path in [*(folder / "pose").glob("*.txt"), *(folder / "intrinsic").glob("*.txt")]:
            write_float32_exact(path)
    built = {
        "preset": args.preset,
        "seed": args.seed,
        "mesh": args.mesh,
        "errors": args.errors,
        "exact_pose_text": bool(args.exact_pose_text),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    return Source(root, scene.name, folder, "masks2d", args.frame_stride or 1, built)


def write_float32_exact(path: Path) -> None:
    """Rewrites a matrix text file with 17 significant digits of its float32 values, so a
    float64 parse (the release's ``np.loadtxt``) gives the float32 value ovmap's loader keeps."""
    m = np.loadtxt(path).astype(np.float32).astype(np.float64)
    path.write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in m) + "\n")


def compose_ours(source: Source, args) -> tuple[object, list[str], list[str]]:
    """``experiment=ovmap_reference`` on the source scene with the release's switches that
    this checkout has (each tried alone: a key the schema lacks fails to compose) and the
    user's overrides last; returns (cfg, switches used, switches missing)."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    base = [
        "experiment=ovmap_reference",
        "dataset=scannet",
        f"dataset.root={source.root}",
        f"dataset.scenes=[{source.name}]",
        f"dataset.frame_stride={source.frame_stride}",
        "segmenter=precomputed",
        f"segmenter.folder={source.masks_folder}",
        f"segmenter.min_score={args.min_score}",
        "superpoints=felzenszwalb",
        "superpoints.k_thresh=0.05",
        "superpoints.seg_min_verts=20",
        "pipeline.log_every=0",
    ]
    switches = list(RELEASE_SWITCHES[args.depth])
    if args.depth == "sup":  # build_scene_point_cloud fuses every image_iter-th (2 for 1) frame
        switches.append(
            f"depth.cloud_stride={2 if source.frame_stride == 1 else source.frame_stride}"
        )
    used, missing = [], []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for switch in switches:
            try:
                compose("config", [*base, *used, switch])
            except Exception:  # an unknown key or option: not in this checkout
                missing.append(switch)
            else:
                used.append(switch)
        cfg = compose("config", [*base, *used, *args.override])
    return cfg, used, missing


# ------------------------------------------------------------------ ours, stage by stage
@dataclass
class FrameStages:
    """One frame's clouds through the lift's steps (numpy; labels 0 = none)."""

    name: str
    depth_mm: np.ndarray  # (H, W) int64 the depth the lift unprojects, whole mm
    unprojected: tuple  # (xyz (P, 3) float64, label (P,))
    voxelized: tuple
    smoothed: tuple
    filtered: tuple  # the labelled points that stay (drop_unlabelled)
    groups: list  # per 2D mask (ascending label): sorted scene point indices


def _cloud(c) -> tuple[np.ndarray, np.ndarray]:
    return c.xyz.detach().cpu().numpy().astype(np.float64), c.label.cpu().numpy()


def run_ours(cfg, args) -> dict:
    """ovmap's stages one by one (the ops of ``ovmap/ops/lift.py`` with the settings of the
    instantiated lift stage; the merge levels with ``merge_frame_pair``; the vote and
    post-process stages), and the pipeline end to end on a fresh instantiation."""
    from hydra.utils import instantiate

    from ovmap.ops.lift import (
        attach_to_scene,
        filter_frame_masks,
        smooth_frame_labels,
        unproject_labels,
        voxelize_frame_cloud,
    )
    from ovmap.ops.merge import merge_frame_pair
    from ovmap.stages.lift import groups_per_frame, labels_on_depth_grid

    dataset = instantiate(cfg.dataset)
    name = dataset.scene_names()[0]
    scene = dataset.load_scene(name)
    pipeline = instantiate(cfg.pipeline)
    segmenter = instantiate(cfg.segmenter)
    lift, merge = pipeline.lift, pipeline.merge
    points = scene.points
    t0 = time.perf_counter()
    sp = pipeline.superpoints.run(scene)
    pipeline.depth.prepare(scene)
    segmenter.prepare(scene)
    precision = getattr(lift, "precision", "float32")
    depth_scale = getattr(lift, "depth_scale", None)
    frames, leaves, skipped_depth = [], [], []
    leaves_equal = True
    for i in range(len(scene.frames)):
        frame = scene.frames[i]
        if not bool((frame.depth > 0).any()):
            skipped_depth.append(frame.name)
            continue
        masks = segmenter(frame)
        depth = pipeline.depth(points, [frame])  # (1, H, W)
        labels = labels_on_depth_grid(masks, frame)[None]
        K = frame.K[None].to(points.dtype)
        c2w = frame.cam_to_world[None].to(points.dtype)
        cloud = unproject_labels(labels, depth.to(points.dtype), K, c2w, precision, depth_scale)
        rec = {"unprojected": _cloud(cloud), "depth_mm": _mm(depth[0].numpy())}
        if lift.voxel_size is not None:
            cloud = voxelize_frame_cloud(
                cloud, lift.voxel_size, getattr(lift, "voxel_order", "pixel")
            )
        rec["voxelized"] = _cloud(cloud)
        if lift.smooth_k:
            cloud = cloud._replace(label=smooth_frame_labels(cloud, lift.smooth_k))
        rec["smoothed"] = _cloud(cloud)
        if lift.mask_filter is not None:
            cloud = cloud._replace(label=filter_frame_masks(cloud, **lift.mask_filter.asdict()))
        if lift.drop_unlabelled:
            cloud = cloud.select(cloud.label > 0)
        rec["filtered"] = _cloud(cloud)
        if precision == "float64":
            cloud = cloud._replace(
                xyz=cloud.xyz.to(torch.float32), depth=cloud.depth.to(torch.float32)
            )
        near = attach_to_scene(points, cloud, K, c2w, tuple(labels.shape[1:]), lift.radius)
        lab = cloud.label[near.source]
        keep = lab > 0
        pt, lb = near.point[keep].numpy(), lab[keep].numpy()
        groups = [np.sort(pt[lb == g]) for g in np.unique(lb)]
        leaf = groups_per_frame(lift(points, [frame], [masks], depths=[depth[0]]), 1)[0]
        leaf_sets = _groups_as_lists(leaf)
        leaves_equal &= [set(g) for g in leaf_sets] == [set(g.tolist()) for g in groups]
        frames.append(FrameStages(frame.name, groups=groups, **rec))
        leaves.append(leaf)
    # the merge tree, level by level (TreeMerger's pairing, with the stage's settings)
    nodes = [g for g in leaves if g.num_groups] if merge.skip_empty_frames else list(leaves)
    tree = tree_levels(
        nodes,
        lambda a, b: merge_frame_pair(a, b, merge.threshold, merge.rule, compare=merge.compare),
    )
    levels = [[_groups_as_votes(g) for g in level] for level in tree]
    merged = merge.refine(tree[-1][0], points)
    voted = pipeline.vote(sp.superpoint, merged, sp.num_superpoints)
    post = pipeline.postprocess.run(points, voted.point_group)
    stage_seconds = time.perf_counter() - t0
    # end to end, a fresh pipeline and segmenter from the same config
    t0 = time.perf_counter()
    e2e_pipeline = instantiate(cfg.pipeline)
    imap = e2e_pipeline.run(scene, instantiate(cfg.segmenter))
    trace = e2e_pipeline.trace
    return {
        "scene": scene,
        "superpoints": sp.superpoint.numpy(),
        "frames": frames,
        "skipped_no_depth": skipped_depth,
        "leaves_equal_stage": bool(leaves_equal),
        "levels": levels,
        "voted": voted.point_group.numpy(),
        "post": post.point_instance.numpy(),
        "final": post.point_instance.numpy(),
        "e2e": imap.point_instance.numpy(),
        "e2e_merged_equal": _groups_equal(trace.merged.as_groups(), merged.as_groups()),
        "seconds": {"stages": round(stage_seconds, 1), "e2e": round(time.perf_counter() - t0, 1)},
    }


def _groups_as_lists(groups) -> list[list[int]]:
    """Each group's points (sorted) of canonical ``Groups``."""
    pts, grp = groups.point_idx.numpy(), groups.group_idx.numpy()
    cut = np.searchsorted(grp, np.arange(groups.num_groups + 1))
    return [pts[cut[g] : cut[g + 1]].tolist() for g in range(groups.num_groups)]


def _groups_as_votes(groups) -> list[dict[int, int]]:
    """Each group as {point: votes} (the release's lists with duplicates, counted)."""
    pts, grp, vot = (t.numpy() for t in (groups.point_idx, groups.group_idx, groups.votes))
    cut = np.searchsorted(grp, np.arange(groups.num_groups + 1))
    return [
        dict(zip(pts[cut[g] : cut[g + 1]].tolist(), vot[cut[g] : cut[g + 1]].tolist()))
        for g in range(groups.num_groups)
    ]


def _groups_equal(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a[:3], b[:3]))


# ------------------------------------------------------------------ the release, stage by stage
def release_args(main, layout, name: str, image_size, depth: str, image_iter: int):
    """The release's own ``get_args`` on ``scripts/build_ovmap.sh``'s command line (ScanNet,
    CropFormer masks read back from their saved PNGs, overlap ``lo2``, 3 cm voxels)."""
    argv = [
        "ovmap.py",
        *("--dataset_type", "scannetv2", "--mask_model", "cropformer"),
        *("--part", "0", "--subprocess_num", "1"),
        *("--rgb_path", str(layout.rgb_path), "--pcd_path", str(layout.pcd_path)),
        *("--save_path", str(layout.save_path), "--save_2dmask_path", str(layout.mask_path)),
        *("--img_size", f"{image_size[0]},{image_size[1]}"),
        *("--overlap_criterion", "lo2", "--voxel_size", "0.03"),
        *("--image_iter", str(image_iter), "--depth_type", DEPTHS[depth]),
        *("--working_dir", str(layout.work), "--developing"),
    ]
    saved = sys.argv
    try:
        sys.argv = argv
        args = main.get_args()
    finally:
        sys.argv = saved
    args.train_scenes, args.val_scenes = [], [name]  # as its __main__ reads the split files
    args.replica_scenes, args.real_world_scenes = [], []
    return args


def release_e2e(main, args, layout, name: str, voxelize) -> np.ndarray:
    """``seg_pcd`` as the release's ``__main__`` calls it; its saved labels."""
    out = layout.save_path / f"{name}.pth"
    out.unlink(missing_ok=True)  # seg_pcd returns at once when its output exists
    main.seg_pcd(args, name, "debug", voxelize)
    return np.asarray(torch.load(out, weights_only=False))


def release_stages(main, mods, args, name: str, voxelize) -> dict:
    """The release's steps one by one, each its own function where it has one
    (``get_pcd``, ``Voxelize``, ``nearest_neighbor_smoothing``, ``cluster_filtering``,
    ``filter_pcd_mp``, ``pairwise_frames``, ``merge_2_frames_FGP``, ``dominant_voting``,
    ``remove_small_group``, ``num_to_natural``); the few lines ``seg_pcd`` writes inline (the
    3 cm attach, the last 0.6 m transfer) are repeated from it with its own calls."""
    import open3d as o3d

    ovu, dpu, util = mods["ovmap_util"], mods["depth_pc_util"], mods["util"]
    rgb = Path(args.rgb_path) / name
    color_names = sorted(os.listdir(rgb / "color"), key=lambda a: int(a.split(".")[0]))
    color_names = color_names[:: args.image_iter]
    dense = None
    if args.depth_type == "sup_depth":
        cache = Path(f"data/{args.dataset_type}/process_saved/depth_from_pc/{name}")
        if not cache.is_dir() or sum(1 for _ in cache.iterdir()) < len(color_names):
            dense = dpu.build_scene_point_cloud(args, color_names, name, False)
    frames, pcd_list = [], []
    for color_name in color_names:
        pcd = ovu.get_pcd(args, name, color_name, "debug", dense)
        stem = color_name[:-4]
        if len(pcd["coord"]) == 0:
            frames.append({"name": stem, "skipped": True})
            continue
        rec = {"name": stem, "unprojected": (pcd["coord"].copy(), pcd["group"].copy())}
        rec["depth_mm"] = _mm(_release_depth(args, dpu, rgb, name, stem))
        pcd = voxelize(pcd)
        rec["voxelized"] = (pcd["coord"].copy(), pcd["group"].copy())
        smoothed = dpu.nearest_neighbor_smoothing(pcd["coord"], pcd["group"].copy())
        rec["smoothed"] = (pcd["coord"].copy(), smoothed.copy())
        fc, fg = dpu.cluster_filtering(pcd["coord"], smoothed)
        rec["filtered"] = (fc.copy(), fg.copy())
        # the same call on the voxelized points in pixel order (ours keeps that order; the
        # release's Voxelize returns its FNV-hash order, and DBSCAN's labels depend on order)
        pixel, _ = match_points(pcd["coord"], rec["unprojected"][0], 1e-12)
        order = np.argsort(pixel, kind="stable")
        fc2, fg2 = dpu.cluster_filtering(pcd["coord"][order], smoothed[order])
        rec["filtered_pixel_order"] = (fc2, fg2)
        frames.append(rec)
        pcd_list.append(pcd)
    # the release's own multiprocess filter (serial here) must give the split calls' result
    pooled = dpu.filter_pcd_mp(args, [copy.deepcopy(p) for p in pcd_list])
    kept = [f for f in frames if not f.get("skipped")]
    pool_equal = all(
        np.array_equal(p["coord"], f["filtered"][0])
        and np.array_equal(p["group"], f["filtered"][1])
        for p, f in zip(pooled, kept)
    )
    # seg_pcd's 3 cm attach (inline in seg_pcd)
    scene_pcd = o3d.io.read_point_cloud(str(Path(args.pcd_path) / "val" / f"{name}.ply"))
    scene_coord = np.copy(np.asarray(scene_pcd.points))
    scene_t = torch.tensor(scene_coord).cuda().contiguous().float()
    scene_offset = torch.tensor(scene_t.shape[0]).cuda()
    g2s_list = []
    for f, pd in zip(kept, pooled):
        inst_coord = torch.tensor(pd["coord"]).cuda().contiguous().float()
        inst_offset = torch.tensor(inst_coord.shape[0]).cuda()
        indices, dis = main.pointops.knn_query(1, inst_coord, inst_offset, scene_t, scene_offset)
        indices = indices.cpu().numpy().flatten()
        indices = indices[indices != -1]
        if len(indices) == 0:
            f["attach_skipped"] = True
            continue
        scene_group = pd["group"][indices].astype(np.int16)
        scene_group[dis.reshape(-1).cpu().numpy() > ATTACH_RADIUS] = -1
        g2s = defaultdict(list)
        for gid in np.unique(scene_group):
            if gid != -1:
                g2s[gid].extend(np.where(scene_group == gid)[0])
        g2s_list.append(g2s)
        f["groups"] = [np.asarray(v) for _, v in sorted(g2s.items())]
    scene_coord = scene_t.cpu().numpy()
    levels = [[_release_node(g) for g in g2s_list]]
    while len(g2s_list) != 1:
        tasks = [(a, b, args) for a, b in util.pairwise_frames(g2s_list)]
        g2s_list = [ovu.merge_2_frames_FGP(t) for t in tasks]
        levels.append([_release_node(g) for g in g2s_list])
    seg_json = "data/scannetv2/input/org_process/mesh_segmentation/0.05_20"
    seg_json += f"/{name}_vh_clean_2.0.050000.segs.json"
    voted = ovu.dominant_voting(g2s_list[0], seg_json)
    post = dpu.nearest_neighbor_smoothing(scene_coord, voted, k=80)
    post = util.num_to_natural(util.remove_small_group(post, args.th))
    # seg_pcd's last transfer to the scene points (inline), 0.6 m
    scene2 = torch.tensor(scene_coord).cuda().contiguous()
    gen = torch.tensor(scene_coord).cuda().contiguous().float()
    idx, dis = main.pointops.knn_query(
        1, gen, torch.tensor(gen.shape[0]).cuda(), scene2, torch.tensor(scene2.shape[0]).cuda()
    )
    final = post[idx.cpu().numpy().reshape(-1)].astype(np.int16)
    final[dis.reshape(-1).cpu().numpy() > FINAL_RADIUS] = -1
    final = util.num_to_natural(final.astype(np.int16))
    return {
        "frames": frames,
        "pool_equal": bool(pool_equal),
        "levels": levels,
        "voted": np.asarray(voted),
        "post": np.asarray(post),
        "final": np.asarray(final),
    }


def _mm(depth: np.ndarray) -> np.ndarray:
    """Depth in whole millimetres (both sides' depth is whole mm once the lift reads it)."""
    return np.round(np.asarray(depth, dtype=np.float64) * 1000.0).astype(np.int64)


def _release_depth(args, dpu, rgb: Path, name: str, stem: str) -> np.ndarray:
    """The depth image ``get_pcd`` unprojects, in metres: the raw PNG, or (``sup_depth``, its
    cache written) the cached synthetic render supplemented by its ``supplement_depth``."""
    import cv2

    raw = cv2.imread(str(rgb / "depth" / f"{stem}.png"), -1) / 1000.0
    if args.depth_type != "sup_depth":
        return raw
    cache = Path(args.working_dir) / f"data/{args.dataset_type}/process_saved/depth_from_pc"
    synthetic = cv2.imread(str(cache / name / f"{stem}.png"), -1) / 1000.0
    return dpu.supplement_depth(raw, synthetic)


def _release_node(g2s: dict) -> list[dict[int, int]]:
    """A merge-tree node of the release (group → point list with duplicates), in its own
    group order, as {point: votes} per group."""
    return [dict(Counter(int(i) for i in v)) for v in g2s.values()]


def run_release(release: Path, layout, name: str, image_size, args) -> dict:
    """The release end to end (and, for ``--depth sup``, a first cold run that renders its
    synthetic depth cache) and stage by stage, with stable argsort; then ``--as-shipped``."""
    log = io.StringIO()
    out: dict = {}
    cwd = os.getcwd()
    os.environ.setdefault("TQDM_DISABLE", "1")
    try:
        os.chdir(layout.work)
        with release_environment(release, stable_argsort, layout.work) as mods, _quiet(log, args):
            main = import_release_module("ovmap_release_main", release / "ovmap.py")
            mods["ovmap_util"] = sys.modules["utils.ovmap_util"]
            rargs = release_args(main, layout, name, image_size, args.depth, args.image_iter)
            voxelize = mods["util"].Voxelize(voxel_size=0.03, mode="train", keys=("coord", "group"))
            t0 = time.perf_counter()
            if args.depth == "sup":  # its first run renders and caches the synthetic depth
                out["e2e_cold"] = release_e2e(main, rargs, layout, name, voxelize)
            out["e2e"] = release_e2e(main, rargs, layout, name, voxelize)
            out["seconds_e2e"] = round(time.perf_counter() - t0, 1)
            t0 = time.perf_counter()
            out.update(release_stages(main, mods, rargs, name, voxelize))
            out["seconds_stages"] = round(time.perf_counter() - t0, 1)
        shipped = []
        for r in range(args.as_shipped):
            sort = None if r == 0 else random_tie_argsort(1000 + r)
            with release_environment(release, sort, layout.work) as mods, _quiet(log, args):
                main = import_release_module("ovmap_release_main", release / "ovmap.py")
                rargs = release_args(main, layout, name, image_size, args.depth, args.image_iter)
                vox = mods["util"].Voxelize(voxel_size=0.03, mode="train", keys=("coord", "group"))
                shipped.append(release_e2e(main, rargs, layout, name, vox))
        out["as_shipped"] = shipped
    finally:
        os.chdir(cwd)
    out["log"] = log.getvalue()
    return out


@contextlib.contextmanager
def _quiet(log: io.StringIO, args):
    """The release's prints go to ``log`` (``--verbose``: to stderr as well)."""
    if args.verbose:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    else:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            yield


# ------------------------------------------------------------------ comparisons
def _frame_row(stage: str, rel: tuple, ours: tuple) -> dict:
    """One frame's cloud at one stage: the points matched by position (1e-6 m), their labels
    compared as partitions (release -1 / ours 0 = no mask)."""
    r_xyz, r_lab = rel
    o_xyz, o_lab = ours
    o_lab = np.where(o_lab > 0, o_lab, -1)
    match, gap = match_points(r_xyz, o_xyz)
    ok = match >= 0
    both = int(ok.sum())
    one_to_one = both == len(r_xyz) == len(o_xyz) and len(np.unique(match[ok])) == both
    rl, ol = r_lab[ok].astype(np.int64), o_lab[match[ok]].astype(np.int64)
    same = one_to_one and same_partition(rl, ol) and bool(np.array_equal(rl == -1, ol == -1))
    return {
        "stage": stage,
        "release_points": len(r_xyz),
        "ours_points": len(o_xyz),
        "matched": both,
        "max_gap_m": gap,
        "identical": bool(same),
        "ari": adjusted_rand_index(rl, ol) if both else float("nan"),
    }


def _attach_row(rel_groups: list, ours_groups: list, n: int) -> dict:
    rs = sorted(tuple(np.sort(g).tolist()) for g in rel_groups)
    os_ = sorted(tuple(np.sort(g).tolist()) for g in ours_groups)
    return {
        "stage": "3 cm attach (group → indices)",
        "release_groups": len(rel_groups),
        "ours_groups": len(ours_groups),
        "identical": rs == os_,
        "ari": adjusted_rand_index(_first_label(rel_groups, n), _first_label(ours_groups, n)),
    }


def _first_label(groups: list, n: int) -> np.ndarray:
    """(n,) the group (by position) of each point, -1 none; a point in several takes the
    last (per frame the groups are disjoint)."""
    out = np.full(n, -1, np.int64)
    for g, idx in enumerate(groups):
        out[np.asarray(idx, dtype=np.int64)] = g
    return out


def _top_vote(node: list[dict[int, int]], n: int) -> np.ndarray:
    """(n,) each point's group with the most votes in a merge node (ties: the lower), -1."""
    best = np.full(n, -1, np.int64)
    votes = np.zeros(n, np.int64)
    for g, members in enumerate(node):
        idx = np.fromiter(members.keys(), np.int64, len(members))
        v = np.fromiter(members.values(), np.int64, len(members))
        better = v > votes[idx]
        best[idx[better]], votes[idx[better]] = g, v[better]
    return best


def compare(rel: dict, ours: dict, n: int) -> dict:
    """Every stage's rows, the first stage that differs, and the end-to-end figures."""
    from ovmap.compare import scene_ap

    rows = []
    rel_frames = [f for f in rel["frames"] if not f.get("skipped")]
    by_name = {f.name: f for f in ours["frames"]}
    per_frame = defaultdict(list)
    frame_names = [f["name"] for f in rel_frames]
    for f in rel_frames:
        o = by_name.get(f["name"])
        if o is None:
            per_frame["frames"].append({"frame": f["name"], "missing_in_ours": True})
            continue
        differ = f["depth_mm"] != o.depth_mm
        per_frame["depth"].append(
            {
                "frame": f["name"],
                "identical": not bool(differ.any()),
                "ari": float("nan"),
                "release_points": int((f["depth_mm"] > 0).sum()),
                "ours_points": int((o.depth_mm > 0).sum()),
                "pixels_differ": int(differ.sum()),
                "max_diff_mm": int(np.abs(f["depth_mm"] - o.depth_mm).max()),
            }
        )
        for stage in ("unprojected", "voxelized", "smoothed", "filtered", "filtered_pixel_order"):
            mine = getattr(o, "filtered" if stage == "filtered_pixel_order" else stage)
            per_frame[stage].append({"frame": f["name"], **_frame_row(stage, f[stage], mine)})
        if "groups" in f:
            per_frame["attach"].append(
                {"frame": f["name"], **_attach_row(f["groups"], o.groups, n)}
            )
    titles = {
        "depth": "depth the lift reads (mm)",
        "unprojected": "unprojected cloud",
        "voxelized": "voxelized 3 cm",
        "smoothed": "kNN-20 smoothed labels",
        "filtered": "cluster filter",
        "filtered_pixel_order": "  (release's filter, its input in pixel order)",
        "attach": "3 cm attach (group → indices)",
    }
    for key, title in titles.items():
        items = per_frame[key]
        aris = [r["ari"] for r in items if np.isfinite(r["ari"])]
        rows.append(
            {
                "stage": title,
                "diagnostic": key == "filtered_pixel_order",
                "items": f"{len(items)} frames"
                + (
                    f", {sum(r['pixels_differ'] for r in items)} px differ"
                    if key == "depth"
                    else ""
                ),
                "identical": f"{sum(r['identical'] for r in items)}/{len(items)}",
                "all_identical": all(r["identical"] for r in items)
                and len(items) == len(rel_frames),
                "ari_min": min(aris) if aris else float("nan"),
                "ari_mean": float(np.mean(aris)) if aris else float("nan"),
                "release": int(
                    sum(r.get("release_points", r.get("release_groups", 0)) for r in items)
                ),
                "ours": int(sum(r.get("ours_points", r.get("ours_groups", 0)) for r in items)),
            }
        )
    level_rows = []
    for lvl, (rl, ol) in enumerate(zip(rel["levels"], ours["levels"])):
        nodes = min(len(rl), len(ol))
        same_nodes = sum(rl[j] == ol[j] for j in range(nodes))
        same_groups = sum(a == b for j in range(nodes) for a, b in zip(rl[j], ol[j]))
        aris = [adjusted_rand_index(_top_vote(rl[j], n), _top_vote(ol[j], n)) for j in range(nodes)]
        row = {
            "stage": f"merge level {lvl}",
            "items": f"{len(rl)}/{len(ol)} nodes",
            "identical": f"{same_nodes}/{max(len(rl), len(ol))}",
            "all_identical": len(rl) == len(ol) and same_nodes == len(rl),
            "ari_min": min(aris) if aris else float("nan"),
            "ari_mean": float(np.mean(aris)) if aris else float("nan"),
            "release": sum(len(x) for x in rl),
            "ours": sum(len(x) for x in ol),
            "groups_identical": same_groups,
        }
        level_rows.append(row)
    if len(rel["levels"]) != len(ours["levels"]):
        level_rows.append(
            {
                "stage": "merge levels",
                "items": f"{len(rel['levels'])}/{len(ours['levels'])} levels",
                "identical": "no",
                "all_identical": False,
                "ari_min": float("nan"),
                "ari_mean": float("nan"),
                "release": len(rel["levels"]),
                "ours": len(ours["levels"]),
            }
        )
    rows += level_rows
    for key, title in (
        ("voted", "dominant voting"),
        ("post", "kNN-80 + small-instance removal"),
        ("final", "final labels"),
    ):
        a, b = rel[key].astype(np.int64), ours[key].astype(np.int64)
        rows.append(
            {
                "stage": title,
                "items": f"{n} points",
                "identical": "ids"
                if np.array_equal(a, b)
                else ("partition" if same_partition(a, b) else "no"),
                "all_identical": bool(np.array_equal(a, b)),
                "ari_min": adjusted_rand_index(a, b),
                "ari_mean": adjusted_rand_index(a, b),
                "release": len(np.unique(a[a >= 0])),
                "ours": len(np.unique(b[b >= 0])),
            }
        )
    first = next(
        (r["stage"] for r in rows if not r["all_identical"] and not r.get("diagnostic")), None
    )
    gt = ours["scene"].gt.instance_ids
    ap = {
        "release": scene_ap(torch.from_numpy(rel["e2e"].astype(np.int64)), gt),
        "ours": scene_ap(torch.from_numpy(ours["e2e"].astype(np.int64)), gt),
    }
    e2e = {
        "release_driver_equals_seg_pcd": bool(np.array_equal(rel["final"], rel["e2e"])),
        "ours_driver_equals_pipeline": bool(np.array_equal(ours["final"], ours["e2e"])),
        "ours_merge_driver_equals_pipeline": ours["e2e_merged_equal"],
        "ours_ops_equal_lift_stage": ours["leaves_equal_stage"],
        "release_filter_pool_equals_split_calls": rel["pool_equal"],
        "identical_ids": bool(
            np.array_equal(rel["e2e"].astype(np.int64), ours["e2e"].astype(np.int64))
        ),
        "same_partition": same_partition(rel["e2e"], ours["e2e"]),
        "ari": adjusted_rand_index(rel["e2e"], ours["e2e"]),
        "agree_share": float(np.mean(_matched_labels(rel["e2e"], ours["e2e"]))),
        "instances": {"release": _count(rel["e2e"]), "ours": _count(ours["e2e"])},
        "ap": ap,
    }
    if "e2e_cold" in rel:
        e2e["release_cold_vs_warm_ari"] = adjusted_rand_index(rel["e2e_cold"], rel["e2e"])
        e2e["ap"]["release_cold"] = scene_ap(torch.from_numpy(rel["e2e_cold"].astype(np.int64)), gt)
    shipped = []
    for r, labels in enumerate(rel.get("as_shipped", [])):
        shipped.append(
            {
                "run": r,
                "argsort": "numpy's own" if r == 0 else f"random ties (seed {1000 + r})",
                "ari_vs_stable": adjusted_rand_index(labels, rel["e2e"]),
                "ari_vs_ours": adjusted_rand_index(labels, ours["e2e"]),
                "agree_share_vs_ours": float(np.mean(_matched_labels(labels, ours["e2e"]))),
                "ap": scene_ap(torch.from_numpy(labels.astype(np.int64)), gt),
            }
        )
    return {
        "rows": rows,
        "first_difference": first,
        "per_frame": dict(per_frame),
        "frames": frame_names,
        "end_to_end": e2e,
        "as_shipped": shipped,
    }


def _count(labels: np.ndarray) -> int:
    return len(np.unique(labels[labels >= 0]))


def _matched_labels(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) whether each point's label agrees once each label of ``a`` is mapped to the label
    of ``b`` it shares most points with (-1 ↔ -1 fixed)."""
    a, b = a.astype(np.int64), b.astype(np.int64)
    pairs, counts = np.unique(np.stack([a, b], 1), axis=0, return_counts=True)
    order = np.lexsort((-counts, pairs[:, 0]))
    first = np.unique(pairs[order, 0], return_index=True)[1]
    mapping = dict(zip(pairs[order[first], 0].tolist(), pairs[order[first], 1].tolist()))
    mapping[-1] = -1
    return np.array([mapping.get(x, -2) for x in a.tolist()]) == b


# ------------------------------------------------------------------ printing
def print_report(result: dict, header: list[str]) -> None:
    out = sys.stdout
    for line in header:
        print(line, file=out)
    print(file=out)
    cols = ("stage", "items", "identical", "ARI min", "ARI mean", "release", "ours")
    print("| " + " | ".join(cols) + " |", file=out)
    print("|" + "---|" * len(cols), file=out)
    for r in result["rows"]:
        cells = [
            r["stage"],
            r["items"],
            str(r["identical"]),
            _f(r["ari_min"]),
            _f(r["ari_mean"]),
            str(r["release"]),
            str(r["ours"]),
        ]
        print("| " + " | ".join(cells) + " |", file=out)
    print(file=out)
    print(f"first stage that differs: {result['first_difference'] or 'none'}", file=out)
    e = result["end_to_end"]
    print(
        "end to end: identical ids {identical_ids}, same partition {same_partition}, "
        "ARI {ari:.4f}, {share:.2%} of points agree, instances release {ri} / ours {oi}".format(
            share=e["agree_share"], ri=e["instances"]["release"], oi=e["instances"]["ours"], **e
        ),
        file=out,
    )
    for who in ("release", "ours", "release_cold"):
        if who in e["ap"]:
            a = e["ap"][who]
            print(
                f"class-agnostic AP / AP50 / AP25 ({who}): "
                f"{100 * a['ap']:.1f} / {100 * a['ap50']:.1f} / {100 * a['ap25']:.1f}",
                file=out,
            )
    print(
        "checks: release stage driver == seg_pcd {a}; ours stage driver == pipeline {b} "
        "(merge {c}); ours ops == lift stage {d}; release filter pool == split calls {f}".format(
            a=e["release_driver_equals_seg_pcd"],
            b=e["ours_driver_equals_pipeline"],
            c=e["ours_merge_driver_equals_pipeline"],
            d=e["ours_ops_equal_lift_stage"],
            f=e["release_filter_pool_equals_split_calls"],
        ),
        file=out,
    )
    if "release_cold_vs_warm_ari" in e:
        print(
            f"release first (cold, unrounded render) vs later runs (cached mm PNGs): "
            f"ARI {e['release_cold_vs_warm_ari']:.4f}",
            file=out,
        )
    if result["as_shipped"]:
        print("\nthe release as shipped (its voxel representative after an unstable argsort):")
        print("| run | argsort | ARI vs stable | ARI vs ours | agree vs ours | AP / AP50 |")
        print("|---|---|---|---|---|---|")
        for s in result["as_shipped"]:
            print(
                f"| {s['run']} | {s['argsort']} | {s['ari_vs_stable']:.4f} | "
                f"{s['ari_vs_ours']:.4f} | {s['agree_share_vs_ours']:.2%} | "
                f"{100 * s['ap']['ap']:.1f} / {100 * s['ap']['ap50']:.1f} |"
            )


def _f(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.4f}"


# ------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--release", type=Path, required=True, help="your clone of teamROBI/OV-MAP")
    p.add_argument("--preset", default="tiny", choices=("tiny", "default", "scannet"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mesh", default="exact", choices=("exact", "reconstructed"))
    p.add_argument("--errors", default="iid", choices=("iid", "consistent"))
    p.add_argument("--scannet-format", type=Path, default=None, metavar="SCENE_FOLDER")
    p.add_argument("--masks-folder", default="masks2d")
    p.add_argument(
        "--exact-pose-text",
        action="store_true",
        help="synthetic scenes: pose and intrinsics files with 17 digits of their float32 "
        "values (the writer's 9 digits parse to float64 values < 1e-8 off the float32 ones "
        "ovmap's loader keeps)",
    )
    p.add_argument(
        "--frame-stride",
        type=int,
        default=None,
        help="every n-th frame (ours dataset.frame_stride, the release's --image_iter); "
        "default 1 for synthetic scenes, 10 for --scannet-format",
    )
    p.add_argument("--depth", default="raw", choices=tuple(DEPTHS), help="raw | sup (supplemented)")
    p.add_argument(
        "--min-score", type=float, default=0.7, help="the release keeps CropFormer masks >= this"
    )
    p.add_argument("--segmentator", type=Path, default=None, help="a ScanNet Segmentator binary")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--as-shipped", type=int, default=0, metavar="R")
    p.add_argument("--out", type=Path, default=None, help="JSON of everything")
    p.add_argument("--work", type=Path, default=None, help="keep the working folder here")
    p.add_argument("--verbose", action="store_true", help="show the release's own prints")
    p.add_argument(
        "--knn-fma",
        action="store_true",
        help="the CPU kNN with the kernel's squared distance fused as nvcc may fuse it",
    )
    args = p.parse_args(argv)
    return args


def release_masks(source: Source, stems: list[str], scene, min_score: float) -> dict:
    """stem → the release's mask ids (CropFormer's export) of the same masks ours reads:
    scores >= ``min_score`` (float32, as CropFormer's tensor), sampled onto the depth grid as
    ours samples them when the colour size differs, numbered by ascending score."""
    from ovmap.data.types import Masks2D
    from ovmap.segment2d.precomputed import read_masks2d
    from ovmap.stages.lift import labels_on_depth_grid

    frames = {scene.frames[i].name: scene.frames[i] for i in range(len(scene.frames))}
    out = {}
    for stem in stems:
        m = read_masks2d(source.folder / source.masks_folder, stem)
        keep = np.concatenate(
            [[False], m.scores.numpy().astype(np.float32) >= np.float32(min_score)]
        )
        labels = torch.where(torch.from_numpy(keep)[m.labels.long()], m.labels, 0)
        grid = labels_on_depth_grid(Masks2D(labels, m.scores), frames[stem])
        out[stem] = release_mask_ids(grid.numpy(), m.scores.numpy())
    return out


def segmentator_segments(binary: Path, mesh: Path, work: Path) -> np.ndarray:
    """ScanNet's Segmentator (kThresh 0.05, segMinVerts 20) on a copy of ``mesh``."""
    import subprocess

    copy_ = work / "segmentator" / mesh.name
    copy_.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(mesh, copy_)
    subprocess.run([str(binary), str(copy_), "0.05", "20"], check=True, capture_output=True)
    out = copy_.with_name(copy_.stem + ".0.050000.segs.json")
    return np.asarray(json.loads(out.read_text())["segIndices"], dtype=np.int64)


def main(argv=None) -> dict:
    args = parse_args(argv)
    release = args.release.resolve()
    if not (release / "ovmap.py").is_file():
        raise SystemExit(f"{release} has no ovmap.py: give --release your clone of teamROBI/OV-MAP")
    own_work = args.work is None
    work = Path(tempfile.mkdtemp(prefix="ovmap_fidelity_")) if own_work else args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    try:
        return _main(args, release, work)
    except FidelityError as exc:
        raise SystemExit(str(exc)) from None
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def _main(args, release: Path, work: Path) -> dict:
    from ovmap.data.scannet import _frame_ids, mesh_path

    check_release_modules()
    fidelity_common.FUSED_D2 = bool(args.knn_fma)
    source = build_source(args, work)
    cfg, used, missing = compose_ours(source, args)
    args.image_iter = source.frame_stride
    ours = run_ours(cfg, args)
    scene = ours["scene"]
    n = scene.num_points
    all_stems = _frame_ids(source.folder)  # the release picks every image_iter-th itself
    ours_stems = [scene.frames[i].name for i in range(len(scene.frames))]
    segments = ours["superpoints"]
    seg_note = "ovmap's Felzenszwalb segments (superpoints=felzenszwalb, k 0.05, 20)"
    seg_check = None
    if args.segmentator is not None:
        segments = segmentator_segments(args.segmentator, mesh_path(source.folder), work)
        seg_note = f"ScanNet Segmentator {args.segmentator}"
        seg_check = {
            "same_partition": same_partition(segments, ours["superpoints"]),
            "ari": adjusted_rand_index(segments, ours["superpoints"]),
        }
    layout = write_release_scene(
        work / "release",
        source.name,
        source.folder,
        all_stems,
        release_masks(source, ours_stems, scene, args.min_score),
        scene.points.numpy(),
        scene.colors.numpy(),
        segments,
    )
    # frames the release reads but ours skips still need a mask file (empty: no mask)
    for stem in sorted(set(all_stems[:: args.image_iter]) - set(ours_stems)):
        write_release_mask_png(
            layout.mask_path / source.name / f"{stem}.png", np.full(scene.frames[0].image_size, -1)
        )
    image_size = scene.frames[0].image_size
    rel = run_release(release, layout, source.name, image_size, args)
    result = compare(rel, ours, n)
    header = [
        f"scene {source.name} ({source.built or source.folder}); {len(ours_stems)} frames "
        f"(stride {source.frame_stride}), {n} points, depth {args.depth}",
        f"ours: experiment=ovmap_reference + {' '.join(used + args.override) or '(nothing)'}",
        f"switches not in this checkout: {' '.join(missing) or 'none'}",
        f"release: {release} ({_git_head(release)}), argsort made stable, kNN d2 "
        f"{'fused (--knn-fma)' if args.knn_fma else 'unfused'}; segments: {seg_note}",
    ]
    if seg_check is not None:
        header.append(f"Segmentator vs ours' superpoints: {seg_check}")
    print_report(result, header)
    record = {
        "scene": {"name": source.name, "folder": str(source.folder), **source.built},
        "frames": len(ours_stems),
        "frame_stride": source.frame_stride,
        "points": n,
        "depth": args.depth,
        "min_score": args.min_score,
        "knn_d2": "fused (--knn-fma)" if args.knn_fma else "unfused, as the kernel's source reads",
        "ours_overrides": used + args.override,
        "switches_missing": missing,
        "release": {"path": str(release), "commit": _git_head(release)},
        "segments": seg_note,
        "segmentator_vs_ours": seg_check,
        "seconds": {
            "ours": ours["seconds"],
            "release_e2e": rel.get("seconds_e2e"),
            "release_stages": rel.get("seconds_stages"),
        },
        **{k: v for k, v in result.items()},
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(_jsonable(record), indent=1))
        print(f"\nwrote {args.out}")
    return record


def _git_head(repo: Path) -> str:
    import subprocess

    try:
        return subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown commit"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


if __name__ == "__main__":
    main()
