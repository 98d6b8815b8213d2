"""The released SAM3D (Pointcept/SegmentAnything3D) beside ``experiment=baseline_sam3d``, stage by stage.

Give it your clone of the release and a scene; it writes the scene in SAM3D's own layout (the
frames its ``prepare_2d_data.py`` export holds: ``rgb/<scene>/{color,depth,pose,intrinsics}``;
the 2D masks as the PNGs ``get_pcd`` saves and reads back, ``masks/<scene>/<frame>.png``; the
scene points as ``pcd/val/<scene>.pth``; a segs.json for the ensemble), runs the release's own
functions imported from the clone (``sam3d.py``'s ``seg_pcd`` end to end, and its steps one by
one: ``get_pcd``, ``Voxelize``, ``cal_2_scenes`` level by level, ``remove_small_group``,
``num_to_natural``, the last 0.6 m transfer; ``pcd_ensemble`` with ``--ensemble``), runs ovmap's
``experiment=baseline_sam3d`` (``baseline_sam3d_ensemble``) on the same files (its ops one by
one, and the pipeline end to end), and prints where the two agree:

    per-frame unprojected clouds → voxelized 5 cm → every level of the pairwise merge →
    merged cloud less groups < 50 points → labels on the scene points (→ ensemble),
    then both class-agnostic APs.

Rows marked "(ours' op on the release's input)" feed the release's own output of the step
before into ovmap's op of that step: a difference there is the op's, not one carried in. The
column "points in another cell" counts unprojected points whose 5 cm voxel cell differs from
the release's: ovmap's loader keeps depth in float32 metres where the release divides the
uint16 by 1000 in float64, and a point within ~1e-7 m of a cell face may land on the other
side (a different representative for that voxel, or one voxel more or less). The rows "depth
re-read as uint16 / 1000 in float64" run ovmap's ops on the depth as the release reads it
(per frame, and end to end): what is left once that difference is taken out (with
``--exact-pose-text`` the pose files' 9-digit text is taken out as well).

Both read exactly the same frames: the release every file of its colour folder, which holds
every ``--frame-stride``-th frame of the source (the release's export takes every 20th ScanNet
frame, the default for ``--scannet-format``; a synthetic scene's every frame by default), and
ovmap the same with ``dataset.frame_stride``. Frames with an invalid pose are in the release's
folder (its export keeps them) and skipped by ovmap's loader (docs/fidelity.md).

What the release needs and this machine lacks is replaced by exact CPU equivalents
(``fidelity_common``): ``pointops.knn_query`` (its CUDA kernel's float32 arithmetic and tie
order), ``Tensor.cuda`` (a no-op), ``segment_anything`` (only imported: the masks are read back
from their PNGs, as the release does when they exist). ``get_pcd`` resizes the colour to
ScanNet's 640×480 depth grid and indexes it with the depth mask; a scene of another depth size
gets its colour resized to that size (colours carry no labels). ``pcd_ensemble`` ends in a
PLY plot of its labels; the labels are kept instead. The release's voxelizer picks its
representative after an unstable ``np.argsort``; it is made stable here (the first point,
ovmap's pick); ``--as-shipped R`` also runs the release end to end with numpy's own sort and
R - 1 random tie orders, to show the release's own spread.

    PYTHONPATH=/tmp/release-deps .venv/bin/python scripts/fidelity/sam3d_release.py \\
        --release /path/to/SegmentAnything3D --preset tiny --seed 0 --out sam3d_tiny.json
    ... --preset default --mesh reconstructed --ensemble --as-shipped 3
    ... --scannet-format /data/scannet/scans/scene0011_00   (every 20th frame)

The release needs cv2, open3d and PIL (and this script scipy and numba); the script says what to
pip install when one is missing (nothing is installed into ovmap's environment).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import io
import json
import os
import shutil
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import ovmap_release  # noqa: E402
from fidelity_common import (  # noqa: E402
    FidelityError,
    _NumpyArgsort,
    adjusted_rand_index,
    import_release_module,
    match_points,
    random_tie_argsort,
    release_stubs,
    same_partition,
    stable_argsort,
    tree_levels,
    trusted_torch_load,
    write_release_mask_png,
    write_release_scene,
)
from ovmap_release import _count, _git_head, _jsonable, _matched_labels  # noqa: E402

MAIN_NAME = "sam3d_release_main"
"""The name ``sam3d.py`` is imported under (one no package of this project can clash with)."""

RELEASE_STRIDE = 20
"""``scannet-preprocess/prepare_2d_data/prepare_2d_data.py``'s ``--frame_skip`` default."""

SCANNET_DEPTH_SIZE = (480, 640)
"""(H, W) ``get_pcd`` resizes the colour to (``cv2.resize(color_image, (640, 480))``)."""

FINAL_RADIUS = 0.6  # seg_pcd's "dis > 0.6"

SAM3D_MODULES = {
    "cv2": "opencv-python-headless",
    "open3d": "open3d",
    "PIL": "pillow",
    "scipy": "scipy",
    "numba": "numba",
}
"""What ``sam3d.py`` / ``util.py`` import and use (besides torch, numpy), and the CPU kNN needs."""


# ------------------------------------------------------------------ the release's environment
def check_sam3d_modules() -> None:
    """Raises ``FidelityError`` naming what to ``pip install`` when a module is missing."""
    missing = [pkg for mod, pkg in SAM3D_MODULES.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise FidelityError(
            "the released SAM3D needs modules this Python lacks: "
            + ", ".join(missing)
            + ". Install them beside ovmap, e.g. into a folder of their own:\n"
            f"    {sys.executable} -m pip install --no-deps --target /tmp/release-deps "
            + " ".join(missing)
            + "\n    PYTHONPATH=/tmp/release-deps <this command again>"
        )


class ColourAtDepthSize(types.ModuleType):
    """``cv2`` as ``sam3d.py`` sees it, with ``resize`` to the scene's depth size (W, H).

    ``get_pcd`` resizes the colour image to ScanNet's depth size (640, 480) and indexes it with
    the depth mask; for a scene whose depth grid is another size the colour goes to that size.
    Colours ride along in the clouds and never decide a label.

    Example:
        >>> import numpy as np
        >>> fake = types.SimpleNamespace(resize=lambda img, size, *a, **k: size, IMREAD_ANYDEPTH=2)
        >>> shim = ColourAtDepthSize(fake, (320, 240))
        >>> shim.resize(np.zeros((4, 4, 3)), (640, 480)), shim.IMREAD_ANYDEPTH
        ((320, 240), 2)
    """

    def __init__(self, cv2, size_wh: tuple[int, int]):
        super().__init__("cv2")
        self._cv2 = cv2
        self._size = (int(size_wh[0]), int(size_wh[1]))

    def __getattr__(self, name):
        return getattr(self._cv2, name)

    def resize(self, src, dsize, *args, **kwargs):
        return self._cv2.resize(src, self._size, *args, **kwargs)


class Release(NamedTuple):
    """The release's modules as imported inside ``sam3d_environment``."""

    main: types.ModuleType  # sam3d.py
    util: types.ModuleType  # util.py
    partitions: list  # what pcd_ensemble's visualize_partition was given, in call order


@contextlib.contextmanager
def sam3d_environment(
    release: Path,
    argsort: Callable | None = stable_argsort,
    trusted_dir: Path | None = None,
    depth_size: tuple[int, int] = SCANNET_DEPTH_SIZE,
    check: bool = True,
) -> Iterator[Release]:
    """Imports the release's ``util.py`` and ``sam3d.py`` from the clone ``release`` with its
    unavailable pieces replaced, and undoes every replacement on exit.

    ``fidelity_common.release_environment`` does this for the released OV-MAP (``utils/``);
    SAM3D's modules sit at the clone's top level (``util``, ``sam3d``). Replaced while inside:
    ``pointops`` (a stub whose ``knn_query`` is ``fidelity_common.knn_query``),
    ``segment_anything`` (only imported), ``torch.Tensor.cuda`` (returns the tensor),
    ``torch.load`` of files under ``trusted_dir`` (this run's: ``weights_only=False``, as the
    release's torch loaded them). With ``argsort`` the release's ``util`` (its ``Voxelize``)
    sorts with it in place of ``np.argsort``; None keeps numpy's own (the release as shipped).
    ``depth_size`` (H, W) other than 640×480 puts ``ColourAtDepthSize`` in ``sam3d.cv2``.
    ``sam3d.visualize_partition`` (the ensemble's PLY plot) records its labels instead.
    """
    release = Path(release).resolve()
    for name in ("sam3d.py", "util.py"):
        if not (release / name).is_file():
            raise FidelityError(f"{release} has no {name}: not a clone of SegmentAnything3D")
    if check:
        check_sam3d_modules()
    names = ("pointops", "segment_anything", "util", MAIN_NAME)
    saved_modules = {k: sys.modules.get(k) for k in names}
    saved = (torch.Tensor.cuda, torch.load, list(sys.path))
    load = trusted_torch_load(torch.load, trusted_dir)

    try:
        for name in names:
            sys.modules.pop(name, None)
        sys.modules.update(release_stubs())
        sys.path.insert(0, str(release))
        torch.Tensor.cuda = lambda self, *a, **k: self
        torch.load = load
        util = importlib.import_module("util")
        main = import_release_module(MAIN_NAME, release / "sam3d.py")
        if argsort is not None:
            util.np = _NumpyArgsort(argsort)
        if tuple(depth_size) != SCANNET_DEPTH_SIZE:
            main.cv2 = ColourAtDepthSize(main.cv2, (depth_size[1], depth_size[0]))
        partitions: list = []
        main.visualize_partition = lambda coord, group_id, save_path: partitions.append(
            np.asarray(group_id).copy()
        )
        yield Release(main, util, partitions)
    finally:
        torch.Tensor.cuda, torch.load = saved[:2]
        sys.path[:] = saved[2]
        for name, module in saved_modules.items():
            if module is not None:
                sys.modules[name] = module
            else:
                sys.modules.pop(name, None)


# ------------------------------------------------------------------ the scene both read
def release_mask_ids(labels: np.ndarray) -> np.ndarray:
    """(H, W) int16 ids as ``get_pcd`` saves SAM's masks (``num_to_natural``: 0.. in id order,
    -1 = no mask) from ovmap's label image on the depth grid (0 = none, 1..M).

    Example:
        >>> release_mask_ids(np.array([[0, 4, 2], [4, 0, 9]])).tolist()
        [[-1, 1, 0], [1, -1, 2]]
    """
    labels = np.asarray(labels, dtype=np.int64)
    present = np.unique(labels[labels > 0])
    lut = np.full(int(labels.max(initial=0)) + 1, -1, np.int64)
    lut[present] = np.arange(present.shape[0])
    return lut[labels].astype(np.int16)


def build_source(args, work: Path):
    """The scene ``ovmap_release.py`` builds (``ovmap_release.build_source``): a synthetic one
    written in ScanNet's layout with simulated masks, or the user's ScanNet-format folder;
    every option of that script this one lacks at its default."""
    defaults = vars(ovmap_release.parse_args(["--release", str(args.release)]))
    return ovmap_release.build_source(argparse.Namespace(**{**defaults, **vars(args)}), work)


def compose_ours(source, args):
    """``experiment=baseline_sam3d`` (``_ensemble``) on the source scene, the same frames as
    the release's folder (``dataset.frame_stride``), the precomputed masks, the user's
    overrides last."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    overrides = [
        f"experiment={'baseline_sam3d_ensemble' if args.ensemble else 'baseline_sam3d'}",
        "dataset=scannet",
        f"dataset.root={source.root}",
        f"dataset.scenes=[{source.name}]",
        f"dataset.frame_stride={source.frame_stride}",
        "segmenter=precomputed",
        f"segmenter.folder={source.masks_folder}",
        "pipeline.log_every=0",
        *args.override,
    ]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides), overrides


# ------------------------------------------------------------------ ours, stage by stage
def _np_cloud(coord, group) -> tuple[np.ndarray, np.ndarray]:
    return (
        torch.as_tensor(coord).detach().cpu().numpy().astype(np.float64),
        torch.as_tensor(group).detach().cpu().numpy().astype(np.int64),
    )


def unprojected_cloud(depth, labels, K, c2w) -> tuple[np.ndarray, np.ndarray]:
    """One frame's cloud before voxelizing, as ``ovmap.ops.sam3d.frame_clouds`` builds it
    (its first lines with its own ops): (P, 3) float64 world points of the pixels with depth
    > 0 in row-major order, (P,) group ids renumbered 0.., -1 = no mask."""
    from ovmap.ops.camera import unproject_depth
    from ovmap.ops.sam3d import renumber_groups

    f64 = torch.float64
    world = unproject_depth(depth.to(f64), K.to(f64), c2w.to(f64))  # (1, H, W, 3)
    valid = depth > 0
    return _np_cloud(world[valid], renumber_groups(labels[valid].long() - 1))


def run_ours(cfg) -> dict:
    """ovmap's SAM3D stage by stage (the ops of ``ovmap.ops.sam3d`` with the instantiated
    merge stage's settings, the tree level by level as ``CloudTreeMerger`` pairs it) and the
    pipeline end to end on a fresh instantiation; plus each frame's masks for the release."""
    from hydra.utils import instantiate

    from ovmap.ops.sam3d import (
        CloudTreeMerger,
        LabelledCloud,
        ensemble_superpoints,
        merge_cloud_pair,
        remove_small_groups,
        renumber_groups,
        transfer_labels,
    )
    from ovmap.stages.lift import labels_on_depth_grid

    dataset = instantiate(cfg.dataset)
    name = dataset.scene_names()[0]
    scene = dataset.load_scene(name)
    pipeline = instantiate(cfg.pipeline)
    segmenter = instantiate(cfg.segmenter)
    merge, points = pipeline.merge, scene.points
    t0 = time.perf_counter()
    superpoint = pipeline.superpoints.run(scene).superpoint if merge.ensemble else None
    pipeline.depth.prepare(scene)
    segmenter.prepare(scene)
    frames, clouds, clouds64, masks, skipped = [], [], [], {}, []
    depth_scale = float(cfg.dataset.depth_scale)
    for i in range(len(scene.frames)):
        frame = scene.frames[i]
        labels = labels_on_depth_grid(segmenter(frame), frame)  # (H, W)
        masks[frame.name] = release_mask_ids(labels.cpu().numpy())
        if not bool((frame.depth > 0).any()):  # iter_frame_batches skips these
            skipped.append(frame.name)
            continue
        depth = pipeline.depth(points, [frame])  # (1, H, W)
        K, c2w = frame.K[None], frame.cam_to_world[None]
        fc = merge.frame_clouds(depth, labels[None], K, c2w)
        cloud = fc.cloud(0)
        # the depth as the release reads it (uint16 / scale in float64): a diagnostic only
        d64 = torch.round(depth.double() * depth_scale) / depth_scale
        frames.append(
            {
                "name": frame.name,
                "unprojected": unprojected_cloud(depth, labels[None], K, c2w),
                "unprojected_depth64": unprojected_cloud(d64, labels[None], K, c2w),
                "voxelized": _np_cloud(*cloud),
            }
        )
        if cloud.num_points:
            clouds.append(cloud)
        cloud64 = merge.frame_clouds(d64, labels[None], K, c2w).cloud(0)
        if cloud64.num_points:
            clouds64.append(cloud64)
    args = (merge.voxel_size, merge.match_radius, merge.ratio, merge.min_group_points)
    tree = tree_levels(clouds, lambda a, b: merge_cloud_pair(a, b, *args))
    levels = [[_np_cloud(*c) for c in level] for level in tree]
    merged = tree[-1][0]
    kept = LabelledCloud(
        merged.coord, renumber_groups(remove_small_groups(merged.group, merge.min_group_points))
    )
    transfer = transfer_labels(points, kept, merge.transfer_radius)  # (N,)
    out = {
        "scene": scene,
        "frame_names": [scene.frames[i].name for i in range(len(scene.frames))],
        "masks": masks,
        "skipped_no_depth": skipped,
        "frames": frames,
        "levels": levels,
        "merged": _np_cloud(*kept),
        "final": transfer.numpy(),
        "superpoints": None if superpoint is None else superpoint.numpy(),
        "settings": dict(zip(("voxel_size", "match_radius", "ratio", "min_group_points"), args))
        | {"transfer_radius": merge.transfer_radius},
    }
    if merge.ensemble:
        out["ensemble"] = ensemble_superpoints(
            transfer, superpoint, merge.ensemble_min_points, merge.ensemble_ratio
        ).numpy()
    # the same ops on the depth as the release reads it: what is left once that one differs
    tree64 = CloudTreeMerger(*args)
    for cloud in clouds64:
        tree64.push(cloud)
    merged64 = tree64.finish()
    out["final_depth64"] = transfer_labels(
        points,
        LabelledCloud(
            merged64.coord,
            renumber_groups(remove_small_groups(merged64.group, merge.min_group_points)),
        ),
        merge.transfer_radius,
    ).numpy()
    if merge.ensemble:
        out["ensemble_depth64"] = merge.finish(merged64, points, superpoint).numpy()
    staged = out["ensemble"] if merge.ensemble else out["final"]
    out["stage_equals_finish"] = bool(
        np.array_equal(merge.finish(merged, points, superpoint).numpy(), staged)
    )
    out["seconds_stages"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    imap = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    out["e2e"] = imap.point_instance.numpy()
    out["seconds_e2e"] = round(time.perf_counter() - t0, 1)
    return out


# ------------------------------------------------------------------ the release, stage by stage
def release_args(rel: Release, layout) -> argparse.Namespace:
    """The release's own ``get_args`` on its README's command line (saved masks read back:
    no checkpoint), so its defaults (``voxel_size`` 0.05, ``th`` 50) are its own."""
    argv = [
        "sam3d.py",
        *("--rgb_path", str(layout.rgb_path), "--data_path", str(layout.pcd_path)),
        *("--save_path", str(layout.save_path), "--save_2dmask_path", str(layout.mask_path)),
    ]
    saved = sys.argv
    try:
        sys.argv = argv
        return rel.main.get_args()
    finally:
        sys.argv = saved


def release_voxelize(rel: Release, rargs):
    """The voxelizer its ``__main__`` builds."""
    return rel.util.Voxelize(
        voxel_size=rargs.voxel_size, mode="train", keys=("coord", "color", "group")
    )


def release_e2e(rel: Release, rargs, name: str) -> np.ndarray:
    """``seg_pcd`` as the release's ``__main__`` calls it (the scene in its val list, no mask
    generator: the saved masks are read back); its saved labels."""
    out = Path(rargs.save_path) / f"{name}.pth"
    out.unlink(missing_ok=True)  # seg_pcd returns at once when its output exists
    rel.main.seg_pcd(
        name,
        rargs.rgb_path,
        rargs.data_path,
        rargs.save_path,
        None,
        rargs.voxel_size,
        release_voxelize(rel, rargs),
        rargs.th,
        [],
        [name],
        rargs.save_2dmask_path,
    )
    return np.asarray(torch.load(out, weights_only=False))


def release_ensemble(rel: Release, rargs, name: str, segs_json: Path) -> np.ndarray:
    """``pcd_ensemble`` on ``seg_pcd``'s saved labels and the segs.json (what it plots)."""
    rel.partitions.clear()
    rel.main.pcd_ensemble(
        str(segs_json),
        str(Path(rargs.save_path) / f"{name}.pth"),
        str(Path(rargs.data_path) / "val" / f"{name}.pth"),
        str(Path(rargs.save_path) / f"{name}_ensemble.ply"),
    )
    return rel.partitions[-1]


def _copy_cloud(d: dict) -> tuple[np.ndarray, np.ndarray]:
    return np.array(d["coord"], dtype=np.float64), np.array(d["group"], dtype=np.int64)


def release_stages(rel: Release, rargs, name: str) -> dict:
    """``seg_pcd``'s steps one by one with the release's own functions (``get_pcd``,
    ``Voxelize``, ``pairwise_indices``, ``cal_2_scenes``, ``remove_small_group``,
    ``num_to_natural``); its last transfer to the scene points is inline in ``seg_pcd`` and
    repeated from it with its own calls."""
    main, util = rel.main, rel.util
    voxelize = release_voxelize(rel, rargs)
    folder = Path(rargs.rgb_path) / name / "color"
    color_names = sorted(os.listdir(folder), key=lambda a: int(os.path.basename(a).split(".")[0]))
    frames, pcd_list = [], []
    for color_name in color_names:
        pcd = main.get_pcd(name, color_name, rargs.rgb_path, None, rargs.save_2dmask_path)
        rec = {"name": color_name[:-4]}
        if len(pcd["coord"]) == 0:
            frames.append({**rec, "skipped": True})
            continue
        rec["unprojected"] = _copy_cloud(pcd)
        pcd = voxelize(pcd)
        rec["voxelized"] = _copy_cloud(pcd)
        frames.append(rec)
        pcd_list.append(pcd)
    levels = [[_copy_cloud(p) for p in pcd_list]]
    while len(pcd_list) != 1:
        new = []
        for indice in util.pairwise_indices(len(pcd_list)):
            node = main.cal_2_scenes(
                pcd_list, indice, voxel_size=rargs.voxel_size, voxelize=voxelize
            )
            if node is not None:
                new.append(node)
        pcd_list = new
        levels.append([_copy_cloud(p) for p in pcd_list])
    seg_dict = pcd_list[0]
    seg_dict["group"] = util.num_to_natural(util.remove_small_group(seg_dict["group"], rargs.th))
    merged = _copy_cloud(seg_dict)
    # seg_pcd's transfer to the scene points (inline there)
    data_dict = torch.load(Path(rargs.data_path) / "val" / f"{name}.pth")
    scene_coord = torch.tensor(data_dict["coord"]).cuda().contiguous()
    new_offset = torch.tensor(scene_coord.shape[0]).cuda()
    gen_coord = torch.tensor(seg_dict["coord"]).cuda().contiguous().float()
    offset = torch.tensor(gen_coord.shape[0]).cuda()
    gen_group = seg_dict["group"]
    indices, dis = main.pointops.knn_query(1, gen_coord, offset, scene_coord, new_offset)
    indices = indices.cpu().numpy()
    group = gen_group[indices.reshape(-1)].astype(np.int16)
    group[dis.reshape(-1).cpu().numpy() > FINAL_RADIUS] = -1
    final = util.num_to_natural(group.astype(np.int16))
    return {
        "frames": frames,
        "levels": levels,
        "merged": merged,
        "final": np.asarray(final),
    }


def run_release(release: Path, layout, name: str, depth_size, args) -> dict:
    """The release end to end (then ``pcd_ensemble`` with ``--ensemble``) and stage by stage,
    with a stable argsort; then ``--as-shipped``."""
    log = io.StringIO()
    out: dict = {}
    with _quiet(log, args.verbose):
        with sam3d_environment(release, stable_argsort, layout.work, depth_size) as rel:
            rargs = release_args(rel, layout)
            out["settings"] = {"voxel_size": rargs.voxel_size, "th": rargs.th}
            t0 = time.perf_counter()
            out["e2e"] = release_e2e(rel, rargs, name)
            out["seconds_e2e"] = round(time.perf_counter() - t0, 1)
            if args.ensemble:
                out["ensemble"] = release_ensemble(rel, rargs, name, layout.segs_json)
            t0 = time.perf_counter()
            out.update(release_stages(rel, rargs, name))
            out["seconds_stages"] = round(time.perf_counter() - t0, 1)
        shipped = []
        for r in range(args.as_shipped):
            sort = None if r == 0 else random_tie_argsort(1000 + r)
            with sam3d_environment(release, sort, layout.work, depth_size) as rel:
                rargs = release_args(rel, layout)
                run = {"e2e": release_e2e(rel, rargs, name)}
                if args.ensemble:
                    run["ensemble"] = release_ensemble(rel, rargs, name, layout.segs_json)
                shipped.append(run)
        out["as_shipped"] = shipped
    out["log"] = log.getvalue()
    return out


@contextlib.contextmanager
def _quiet(log: io.StringIO, verbose: bool):
    """The release's prints go to ``log`` (``--verbose``: to stderr)."""
    if verbose:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    else:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            yield


# ------------------------------------------------------------------ comparisons
def compare_clouds(rel: tuple, ours: tuple, tol: float = 1e-6) -> dict:
    """Two labelled clouds ((P, 3) coords, (P,) ids, -1 = none): their points matched by
    position (``tol`` metres), and their ids on the matched points.

    ``identical`` is ``"ids"`` when the points come in the same order with the same ids,
    ``"partition"`` when every point matches one to one and the ids are the same up to
    renaming (-1 kept), else ``"no"``.

    Example:
        >>> a = (np.array([[0.0, 0, 0], [1, 0, 0]]), np.array([0, -1]))
        >>> compare_clouds(a, a)["identical"], compare_clouds(a, (a[0][::-1], np.array([-1, 5])))["identical"]
        ('ids', 'partition')
    """
    r_xyz, r_lab = rel
    o_xyz, o_lab = ours
    match, gap = match_points(r_xyz, o_xyz, tol)
    ok = match >= 0
    both = int(ok.sum())
    one_to_one = both == len(r_xyz) == len(o_xyz) and len(np.unique(match[ok])) == both
    rl, ol = r_lab[ok].astype(np.int64), o_lab[match[ok]].astype(np.int64)
    same_order = one_to_one and bool(np.array_equal(match, np.arange(len(match))))
    if same_order and np.array_equal(rl, ol):
        identical = "ids"
    elif one_to_one and same_partition(rl, ol) and np.array_equal(rl == -1, ol == -1):
        identical = "partition"
    else:
        identical = "no"
    return {
        "release_points": len(r_xyz),
        "ours_points": len(o_xyz),
        "matched": both,
        "max_gap_m": gap,
        "identical": identical,
        "ari": adjusted_rand_index(rl, ol) if both else float("nan"),
        "release_groups": _count(r_lab),
        "ours_groups": _count(o_lab),
    }


def cell_flips(rel: tuple, ours: tuple, voxel_size: float) -> int | None:
    """How many points of two clouds of the same pixels in the same order fall in different
    ``voxel_size`` cells (``floor(coord / voxel_size)``, the voxelizers' cells); None when the
    clouds are not of the same length.

    Example:
        >>> a = (np.array([[0.0999999, 0, 0]]), np.array([0]))
        >>> cell_flips(a, (np.array([[0.1000001, 0, 0]]), np.array([0])), 0.05)
        1
    """
    if len(rel[0]) != len(ours[0]):
        return None
    a = np.floor(np.asarray(rel[0], np.float64) / voxel_size)
    b = np.floor(np.asarray(ours[0], np.float64) / voxel_size)
    return int((a != b).any(axis=1).sum())


def compare_labels(rel: np.ndarray, ours: np.ndarray) -> dict:
    """Two labelings of the scene points (-1 = none)."""
    a, b = np.asarray(rel).astype(np.int64), np.asarray(ours).astype(np.int64)
    same = bool(np.array_equal(a, b))
    return {
        "identical": "ids" if same else ("partition" if same_partition(a, b) else "no"),
        "ari": adjusted_rand_index(a, b),
        "agree_share": float(np.mean(_matched_labels(a, b))),
        "release_groups": _count(a),
        "ours_groups": _count(b),
        "differ_points": int((a != b).sum()),
    }


def _ours_on_release_levels(levels: list, settings: dict) -> list[list[tuple]]:
    """Ours' ``merge_cloud_pair`` on each pair of the release's level-l nodes (its pairing;
    an odd last node passes up): what ours makes of the release's own input, per level."""
    from ovmap.ops.sam3d import LabelledCloud, merge_cloud_pair

    args = (settings["voxel_size"], settings["match_radius"], settings["ratio"])
    args += (settings["min_group_points"],)

    def cloud(c):
        return LabelledCloud(torch.from_numpy(c[0]), torch.from_numpy(c[1]))

    out = []
    for nodes in levels[:-1]:
        if any(np.isnan(c[0]).any() for c in nodes):  # the release drops NaN clouds when paired
            out.append(None)
            continue
        nxt = [
            _np_cloud(*merge_cloud_pair(cloud(nodes[j]), cloud(nodes[j + 1]), *args))
            for j in range(0, len(nodes) - 1, 2)
        ]
        if len(nodes) % 2:
            nxt.append(nodes[-1])
        out.append(nxt)
    return out


def _row(
    stage: str, items: str, results: list[dict], diagnostic: bool = False, complete: bool = True
) -> dict:
    """One table row over ``results`` (``compare_clouds`` / ``compare_labels`` records);
    ``complete`` False when the two sides have different numbers of items."""
    aris = [r["ari"] for r in results if np.isfinite(r["ari"])]
    n_ids = sum(r["identical"] == "ids" for r in results)
    n_part = sum(r["identical"] in ("ids", "partition") for r in results)
    return {
        "stage": stage,
        "items": items,
        "identical": f"{n_ids}/{len(results)} ids, {n_part}/{len(results)} partition",
        "all_identical": n_ids == len(results) > 0 and complete,
        "all_same_partition": n_part == len(results) > 0 and complete,
        "diagnostic": diagnostic,
        "ari_min": min(aris) if aris else float("nan"),
        "ari_mean": float(np.mean(aris)) if aris else float("nan"),
        "release": int(sum(r.get("release_points", r.get("release_groups", 0)) for r in results)),
        "ours": int(sum(r.get("ours_points", r.get("ours_groups", 0)) for r in results)),
        "max_gap_m": max((r.get("max_gap_m", 0.0) for r in results), default=0.0),
        "cell_flips": sum(r["cell_flips"] or 0 for r in results if "cell_flips" in r)
        if any("cell_flips" in r for r in results)
        else None,
    }


def compare(rel: dict, ours: dict, args) -> dict:
    """Every stage's rows, the first stage that differs, and the end-to-end figures."""
    from ovmap.compare import scene_ap
    from ovmap.ops.sam3d import LabelledCloud, transfer_labels, voxelize

    rows = []
    rel_frames = [f for f in rel["frames"] if not f.get("skipped")]
    by_name = {f["name"]: f for f in ours["frames"]}
    per_frame: dict[str, list] = {
        "unprojected": [],
        "unprojected_depth64": [],
        "voxelized": [],
        "voxelize_on_release": [],
    }
    missing = [f["name"] for f in rel_frames if f["name"] not in by_name]
    extra_ours = sorted(set(by_name) - {f["name"] for f in rel_frames})
    for f in rel_frames:
        o = by_name.get(f["name"])
        if o is None:
            continue
        for stage in ("unprojected", "voxelized"):
            per_frame[stage].append({"frame": f["name"], **compare_clouds(f[stage], o[stage])})
        voxel = ours["settings"]["voxel_size"]
        per_frame["unprojected"][-1]["cell_flips"] = cell_flips(
            f["unprojected"], o["unprojected"], voxel
        )
        per_frame["unprojected_depth64"].append(
            {
                "frame": f["name"],
                **compare_clouds(f["unprojected"], o["unprojected_depth64"]),
                "cell_flips": cell_flips(f["unprojected"], o["unprojected_depth64"], voxel),
            }
        )
        xyz, lab = f["unprojected"]
        keep = voxelize(torch.from_numpy(xyz), ours["settings"]["voxel_size"]).numpy()
        per_frame["voxelize_on_release"].append(
            {"frame": f["name"], **compare_clouds(f["voxelized"], (xyz[keep], lab[keep]), 1e-12)}
        )
    complete = not missing and not extra_ours
    n = f"{len(rel_frames)}/{len(ours['frames'])} frames"
    rows.append(_row("unprojected cloud", n, per_frame["unprojected"], complete=complete))
    rows.append(
        _row(
            "  unprojected, depth re-read as uint16 / 1000 in float64 (ours' op)",
            n,
            per_frame["unprojected_depth64"],
            diagnostic=True,
        )
    )
    rows.append(_row("voxelized 5 cm", n, per_frame["voxelized"], complete=complete))
    rows.append(
        _row(
            "  voxelize (ours' op on the release's input)",
            n,
            per_frame["voxelize_on_release"],
            diagnostic=True,
        )
    )
    level_results = []
    diag = _ours_on_release_levels(rel["levels"], ours["settings"])
    for lvl in range(1, max(len(rel["levels"]), len(ours["levels"]))):
        rl = rel["levels"][lvl] if lvl < len(rel["levels"]) else []
        ol = ours["levels"][lvl] if lvl < len(ours["levels"]) else []
        res = [compare_clouds(a, b) for a, b in zip(rl, ol)]
        level_results.append(res)
        rows.append(
            _row(
                f"merge level {lvl}",
                f"{len(rl)}/{len(ol)} nodes",
                res,
                complete=len(rl) == len(ol),
            )
        )
        if lvl - 1 < len(diag) and diag[lvl - 1] is not None:
            dres = [compare_clouds(a, b, 1e-12) for a, b in zip(rl, diag[lvl - 1])]
            rows.append(
                _row(
                    "  pair merge (ours' op on the release's input)",
                    f"{len(rl)} nodes",
                    dres,
                    diagnostic=True,
                )
            )
    rows.append(
        _row(
            "merged cloud, groups < 50 dropped",
            "1 cloud",
            [compare_clouds(rel["merged"], ours["merged"])],
        )
    )
    gt = ours["scene"].gt.instance_ids if ours["scene"].gt is not None else None
    points = ours["scene"].points
    r_xyz, r_lab = rel["merged"]
    diag_final = transfer_labels(
        points,
        LabelledCloud(torch.from_numpy(r_xyz), torch.from_numpy(r_lab)),
        ours["settings"]["transfer_radius"],
    ).numpy()
    label_rows = [("final labels (0.6 m transfer)", rel["final"], ours["final"], False)]
    label_rows.append(
        ("  transfer (ours' op on the release's input)", rel["final"], diag_final, True)
    )
    if args.ensemble:
        label_rows.append(("superpoint ensemble", rel["ensemble"], ours["ensemble"], False))
    label_rows.append(
        (
            "  final labels, ours' ops on the depth re-read as uint16 / 1000 in float64",
            rel["final"],
            ours["final_depth64"],
            True,
        )
    )
    if args.ensemble:
        label_rows.append(("  ensemble, the same", rel["ensemble"], ours["ensemble_depth64"], True))
    for title, a, b, is_diag in label_rows:
        c = compare_labels(a, b)
        row = _row(title, f"{len(a)} points", [c], diagnostic=is_diag)
        row["differ_points"] = c["differ_points"]
        rows.append(row)
    first = next((r["stage"] for r in rows if not r["all_identical"] and not r["diagnostic"]), None)
    first_partition = next(
        (r["stage"] for r in rows if not r["all_same_partition"] and not r["diagnostic"]), None
    )
    final_key = "ensemble" if args.ensemble else "e2e"
    rel_final = rel[final_key]
    ours_final = ours["e2e"]

    def ap(labels):
        if gt is None:
            return None
        return scene_ap(torch.from_numpy(np.asarray(labels).astype(np.int64)), gt)

    e2e = {
        "release_driver_equals_seg_pcd": bool(np.array_equal(rel["final"], rel["e2e"])),
        "ours_driver_equals_pipeline": bool(
            np.array_equal(ours["ensemble" if args.ensemble else "final"], ours["e2e"])
        ),
        "ours_ops_equal_finish": ours["stage_equals_finish"],
        "labels": "ensemble" if args.ensemble else "seg_pcd",
        **compare_labels(rel_final, ours_final),
        "ap": {"release": ap(rel_final), "ours": ap(ours_final)},
    }
    if args.ensemble:  # the release leaves its ensemble ids as they fall; ours renumbers them
        e2e["release_renumbered_identical_ids"] = bool(
            np.array_equal(_renumber(rel_final), ours_final.astype(np.int64))
        )
    shipped = []
    for r, run in enumerate(rel.get("as_shipped", [])):
        for key in ("e2e", "ensemble"):
            if key not in run:
                continue
            labels = run[key]
            stable, mine = rel[key], ours["e2e"] if key == final_key else ours["final"]
            shipped.append(
                {
                    "run": r,
                    "labels": "seg_pcd" if key == "e2e" else "ensemble",
                    "argsort": "numpy's own" if r == 0 else f"random ties (seed {1000 + r})",
                    "identical_to_stable": bool(np.array_equal(labels, stable)),
                    "ari_vs_stable": adjusted_rand_index(labels, stable),
                    "ari_vs_ours": adjusted_rand_index(labels, mine),
                    "agree_share_vs_ours": float(np.mean(_matched_labels(labels, mine))),
                    "instances": _count(labels),
                    "ap": ap(labels),
                }
            )
    stable_ap = {"seg_pcd": ap(rel["e2e"])}
    if args.ensemble:
        stable_ap["ensemble"] = ap(rel["ensemble"])
    return {
        "rows": rows,
        "first_difference": first,
        "first_partition_difference": first_partition,
        "per_frame": per_frame,
        "levels": level_results,
        "missing_in_ours": missing,
        "missing_in_release": extra_ours,
        "end_to_end": e2e,
        "as_shipped": shipped,
        "stable_ap": stable_ap,
    }


def _renumber(labels: np.ndarray) -> np.ndarray:
    """Ids renumbered 0.. in id order, -1 kept (the release's ``num_to_natural``)."""
    a = np.asarray(labels).astype(np.int64)
    out = np.full_like(a, -1)
    valid = a >= 0
    out[valid] = np.unique(a[valid], return_inverse=True)[1]
    return out


# ------------------------------------------------------------------ printing
def _f(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.4f}"


def _ap(a) -> str:
    if a is None:
        return "- (no GT)"
    return f"{100 * a['ap']:.1f} / {100 * a['ap50']:.1f} / {100 * a['ap25']:.1f}"


def print_report(result: dict, header: list[str]) -> None:
    for line in header:
        print(line)
    print()
    cols = ("stage", "items", "identical", "ARI min", "ARI mean", "release", "ours", "max gap m")
    cols += ("points in another cell",)
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in result["rows"]:
        cells = [
            r["stage"],
            r["items"],
            r["identical"],
            _f(r["ari_min"]),
            _f(r["ari_mean"]),
            str(r["release"]),
            str(r["ours"]),
            f"{r['max_gap_m']:.1e}",
            "" if r["cell_flips"] is None else str(r["cell_flips"]),
        ]
        print("| " + " | ".join(cells) + " |")
    print()
    print(
        f"first stage that differs: {result['first_difference'] or 'none'} "
        f"(as a partition: {result['first_partition_difference'] or 'none'})"
    )
    if result["missing_in_ours"] or result["missing_in_release"]:
        print(
            f"frames the release reads and ours skips: {result['missing_in_ours']}; "
            f"ours only: {result['missing_in_release']}"
        )
    e = result["end_to_end"]
    print(
        f"end to end ({e['labels']}): identical ids {e['identical'] == 'ids'}, same partition "
        f"{e['identical'] != 'no'}, ARI {e['ari']:.4f}, {e['agree_share']:.2%} of points agree "
        f"({e['differ_points']} ids differ), instances release {e['release_groups']} / ours "
        f"{e['ours_groups']}"
    )
    if "release_renumbered_identical_ids" in e:
        print(
            f"  release's ensemble ids renumbered 0..K-1: identical {e['release_renumbered_identical_ids']}"
        )
    for who in ("release", "ours"):
        print(f"class-agnostic AP / AP50 / AP25 ({who}): {_ap(e['ap'][who])}")
    print(
        f"checks: release stage driver == seg_pcd {e['release_driver_equals_seg_pcd']}; ours "
        f"stage driver == pipeline {e['ours_driver_equals_pipeline']}; ours ops == "
        f"merge.finish {e['ours_ops_equal_finish']}"
    )
    if result["as_shipped"]:
        print("\nthe release as shipped (its voxel representative after an unstable argsort):")
        cols = ("run", "labels", "argsort", "identical to stable", "ARI vs stable")
        cols += ("ARI vs ours", "agree vs ours", "instances", "AP / AP50 / AP25")
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for s in result["as_shipped"]:
            print(
                f"| {s['run']} | {s['labels']} | {s['argsort']} | {s['identical_to_stable']} | "
                f"{s['ari_vs_stable']:.4f} | {s['ari_vs_ours']:.4f} | "
                f"{s['agree_share_vs_ours']:.2%} | {s['instances']} | {_ap(s['ap'])} |"
            )
        for key, a in result["stable_ap"].items():
            print(f"(stable argsort, {key}: AP / AP50 / AP25 {_ap(a)})")


# ------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--release", type=Path, required=True, help="your clone of SegmentAnything3D")
    p.add_argument("--preset", default="tiny", choices=("tiny", "default", "scannet"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mesh", default="exact", choices=("exact", "reconstructed"))
    p.add_argument("--errors", default="iid", choices=("iid", "consistent"))
    p.add_argument("--scannet-format", type=Path, default=None, metavar="SCENE_FOLDER")
    p.add_argument("--masks-folder", default="masks2d")
    p.add_argument(
        "--frame-stride",
        type=int,
        default=None,
        help="every n-th frame in the release's folder and ovmap's dataset.frame_stride; "
        f"default 1 for synthetic scenes, {RELEASE_STRIDE} (the release's export) for "
        "--scannet-format",
    )
    p.add_argument(
        "--exact-pose-text",
        action="store_true",
        help="synthetic scenes: pose and intrinsics files with 17 digits of their float32 "
        "values, so the release's float64 parse gives the values ovmap's loader keeps",
    )
    p.add_argument(
        "--ensemble", action="store_true", help="also pcd_ensemble / baseline_sam3d_ensemble"
    )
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
    if args.frame_stride is None:
        args.frame_stride = RELEASE_STRIDE if args.scannet_format is not None else 1
    if args.frame_stride < 1:
        p.error(f"--frame-stride must be >= 1; got {args.frame_stride}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    release = args.release.resolve()
    if not (release / "sam3d.py").is_file():
        raise SystemExit(
            f"{release} has no sam3d.py: give --release your clone of Pointcept/SegmentAnything3D"
        )
    own_work = args.work is None
    work = Path(tempfile.mkdtemp(prefix="sam3d_fidelity_")) if own_work else args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    try:
        check_sam3d_modules()
        return _main(args, release, work)
    except FidelityError as exc:
        raise SystemExit(str(exc)) from None
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def _main(args, release: Path, work: Path) -> dict:
    import fidelity_common

    from ovmap.data.scannet import _frame_ids

    fidelity_common.FUSED_D2 = bool(args.knn_fma)

    source = build_source(args, work)
    cfg, overrides = compose_ours(source, args)
    ours = run_ours(cfg)
    scene = ours["scene"]
    n = scene.num_points
    stems = _frame_ids(source.folder)[:: source.frame_stride]  # the release's export
    depth_size = tuple(scene.frames[0].image_size)
    masks = dict(ours["masks"])
    no_mask = sorted(set(stems) - set(masks))  # frames ours' loader skips (invalid poses)
    same_frames = stems == ours["frame_names"]
    segments = ours["superpoints"] if ours["superpoints"] is not None else np.zeros(n, np.int64)
    layout = write_release_scene(
        work / "release",
        source.name,
        source.folder,
        stems,
        masks,
        scene.points.numpy(),
        scene.colors.numpy(),
        segments,
    )
    for stem in no_mask:  # the release still reads a mask file for them: no mask
        write_release_mask_png(
            layout.mask_path / source.name / f"{stem}.png", np.full(depth_size, -1, np.int16)
        )
    rel = run_release(release, layout, source.name, depth_size, args)
    result = compare(rel, ours, args)
    header = [
        f"scene {source.name} ({source.built or source.folder}); {len(stems)} frames in the "
        f"release's folder (stride {source.frame_stride}), {len(ours['frame_names'])} in ours', "
        f"{n} points",
        f"ours: {' '.join(overrides)}",
        f"release: {release} ({_git_head(release)}), voxel {rel['settings']['voxel_size']}, th "
        f"{rel['settings']['th']}, argsort made stable, pointops kNN on the CPU (float32, "
        f"{'fused (--knn-fma)' if args.knn_fma else 'unfused'} d2)"
        + ("; ensemble on ours' superpoints" if args.ensemble else ""),
        f"same frames: {same_frames} (the release's folder {len(stems)}, ours "
        f"{len(ours['frame_names'])}; ours' loader skips {no_mask or 'none'})",
    ]
    if no_mask:
        header.append("frames with no mask of ours (invalid pose): written without masks")
    print_report(result, header)
    record = {
        "scene": {"name": source.name, "folder": str(source.folder), **source.built},
        "frames_release_folder": stems,
        "frames_ours": ours["frame_names"],
        "frame_stride": source.frame_stride,
        "same_frames": same_frames,
        "knn_d2": "fused (--knn-fma)" if args.knn_fma else "unfused, as the kernel's source reads",
        "points": n,
        "ours_overrides": overrides,
        "release": {"path": str(release), "commit": _git_head(release), **rel["settings"]},
        "seconds": {
            "ours_stages": ours["seconds_stages"],
            "ours_e2e": ours["seconds_e2e"],
            "release_e2e": rel["seconds_e2e"],
            "release_stages": rel["seconds_stages"],
        },
        **result,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(_jsonable(record), indent=1))
        print(f"\nwrote {args.out}")
    return record


if __name__ == "__main__":
    main()
