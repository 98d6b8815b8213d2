"""The released MaskClustering (PKU-EPIC/MaskClustering, CVPR 2024) beside
``experiment=baseline_maskclustering``, on the same scene.

Give it your clone of the release and a scene; it writes the scene in the release's ScanNet
layout (``data/scannet/processed/<scene>/``: ``color/<i>.jpg``, ``depth/<i>.png``,
``pose/<i>.txt``, ``intrinsic/intrinsic_{depth,color}.txt``, ``<scene>_vh_clean_2.ply`` and the
2D masks as its CropFormer step leaves them, ``output/mask/<i>.png``, a uint8 partition),
runs the release's own functions imported from the clone (``graph/construction.py``'s
``mask_graph_construction``, ``graph/iterative_clustering.py``'s ``iterative_clustering``,
``utils/post_process.py``'s ``post_process`` with its export of class-agnostic masks; the
config of ``configs/scannet.json`` as ``utils/config.py`` builds it; then ``main.py``'s
``main`` end to end as a check), saves what each stage gave (per frame the masks that survive
and the scene points each claims, the observer thresholds, the final nodes' masks, the objects
with their masks and coverages) and scores the objects with ovmap's evaluator (class-agnostic,
every prediction 1.0). When ``experiment=baseline_maskclustering`` exists in this checkout it
runs it on the same frames and prints the two side by side:

    masks kept per frame (Jaccard of their claimed points) → the node partition of the masks
    (ARI) → the objects (ARI over points, count) → both class-agnostic APs,

and, as a diagnostic, the release's ``post_process`` once more with each node's points listed in
ascending scene order (ours' order) in place of Python's set order, against ours' objects.

Both sides read the same frames: ovmap through ``dataset=scannet segmenter=precomputed`` from a
ScanNet-format folder (a synthetic scene written with its simulated masks, or yours with
``--scannet-format``), the release from its own layout holding those very depth PNGs (linked),
pose and intrinsics files, mesh, and mask PNGs holding the ids ovmap's segmenter gives on the
depth grid (uint8; renumbered in order only if an id exceeds 255). The release's frames are
named by ovmap's frame position (``0 .. T-1``) and it reads them with ``step`` 1 (its config's
10 assumes ScanNet's export names); the release's nearest resize of the masks to its
``image_size`` is made the identity: masks and colour are written on the depth grid, and a
depth grid other than 640×480 is set as the dataset's ``image_size`` (the only thing patched
in the release's dataset). The script checks what the release's dataset reads against ovmap's
frames (depth, poses, intrinsics, mask ids, scene points) and prints the largest differences.

What the release needs and this machine lacks is replaced by exact CPU equivalents
(``fidelity_common``): ``pytorch3d.ops.ball_query`` (first K in index order within the strict
float32 radius, as pytorch3d's kernels) and ``Tensor.cuda`` (a no-op). Open3D's voxel grid,
DBSCAN and statistical outlier removal are the release's own calls (open3d is installed).

    PYTHONPATH=/tmp/release-deps .venv/bin/python scripts/fidelity/maskclustering_release.py \\
        --release /path/to/MaskClustering --preset tiny --seed 0 --out fidelity_mc/
    ... --preset default --mesh reconstructed
    ... --scannet-format /data/scannet/scans/scene0011_00 --frame-stride 10

The release imports cv2, open3d, networkx and tqdm; the script says what to pip install when
one is missing (nothing is installed into ovmap's environment).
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
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import fidelity_common  # noqa: E402
import ovmap_release  # noqa: E402
from fidelity_common import (  # noqa: E402
    FidelityError,
    adjusted_rand_index,
    ball_query,
    import_release_module,
    same_partition,
)
from ovmap_release import _git_head, _jsonable  # noqa: E402

EXPERIMENT = "baseline_maskclustering"
"""ovmap's experiment of the re-implementation (``conf/experiment/<it>.yaml``)."""

CONFIG = "scannet"
"""The release's config (``configs/scannet.json``), as its ``run.py`` uses for ScanNet."""

RELEASE_IMAGE_SIZE = (640, 480)
"""(W, H) ``dataset/scannet.py``'s ``ScanNetDataset.image_size``."""

MAIN_NAME = "maskclustering_release_main"
"""The name ``main.py`` is imported under (one no package of this project can clash with)."""

RELEASE_PACKAGES = ("pytorch3d", "utils", "graph", "dataset", "evaluation", MAIN_NAME)
"""Top-level names the release's modules (and the stand-ins) take in ``sys.modules``."""

MC_MODULES = {
    "cv2": "opencv-python-headless",
    "open3d": "open3d",
    "networkx": "networkx",
    "tqdm": "tqdm",
    "scipy": "scipy",
}
"""What the release's modules import and use (besides torch, numpy), and the stand-ins need."""


# ------------------------------------------------------------------ the release's environment
def check_mc_modules() -> None:
    """Raises ``FidelityError`` naming what to ``pip install`` when a module is missing."""
    missing = [pkg for mod, pkg in MC_MODULES.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise FidelityError(
            "the released MaskClustering needs modules this Python lacks: "
            + ", ".join(missing)
            + ". Install them beside ovmap, e.g. into a folder of their own:\n"
            f"    {sys.executable} -m pip install --no-deps --target /tmp/release-deps "
            + " ".join(missing)
            + "\n    PYTHONPATH=/tmp/release-deps <this command again>"
        )


@dataclass
class Release:
    """The release's modules as imported inside ``maskclustering_environment``, and what the
    recorders around its ``process_masks`` and ``ball_query`` saw (calls unchanged)."""

    config: types.ModuleType  # utils/config.py
    construction: types.ModuleType  # graph/construction.py
    clustering: types.ModuleType  # graph/iterative_clustering.py
    post: types.ModuleType  # utils/post_process.py
    backprojection: types.ModuleType  # utils/mask_backprojection.py
    main: types.ModuleType  # main.py
    seen: dict = field(default_factory=dict)


def _stub_package(name: str, **attrs) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    module.__path__ = []  # a package, so ``pytorch3d.ops`` imports
    module.__fidelity_stub__ = True
    return module


def _ours(name: str) -> bool:
    return name.split(".")[0] in RELEASE_PACKAGES


@contextlib.contextmanager
def maskclustering_environment(release: Path, work: Path, check: bool = True) -> Iterator[Release]:
    """Imports the release's modules from the clone ``release`` with its unavailable pieces
    replaced, runs inside ``work`` (the release opens ``configs/``, ``data/scannet/processed/``
    and writes ``data/prediction/`` relative to its current folder), and undoes it all on exit.

    Replaced while inside: ``pytorch3d`` / ``pytorch3d.ops`` (stub modules whose
    ``ball_query`` is ``fidelity_common.ball_query``, exact on the CPU) and
    ``torch.Tensor.cuda`` (returns the tensor). Recorded, not changed: the arguments and
    results of ``graph.construction.process_masks`` (the global mask list, the boundary
    points, ``visible_frames``, ``contained_masks``, the under-segmented masks) and the number
    of ``ball_query`` calls.
    """
    release = Path(release).resolve()
    for rel_path in (
        "graph/construction.py",
        "graph/iterative_clustering.py",
        "utils/post_process.py",
        "utils/config.py",
        "main.py",
        f"configs/{CONFIG}.json",
    ):
        if not (release / rel_path).is_file():
            raise FidelityError(f"{release} has no {rel_path}: not a clone of MaskClustering")
    if check:
        check_mc_modules()
    saved_modules = {k: v for k, v in sys.modules.items() if _ours(k)}
    saved = (torch.Tensor.cuda, list(sys.path), os.getcwd())
    seen: dict = {"ball_query_calls": 0}

    def recorded_ball_query(*args, **kwargs):
        seen["ball_query_calls"] += 1
        return ball_query(*args, **kwargs)

    try:
        for name in [k for k in sys.modules if _ours(k)]:
            sys.modules.pop(name, None)
        ops = _stub_package("pytorch3d.ops", ball_query=recorded_ball_query)
        sys.modules["pytorch3d"] = _stub_package("pytorch3d", ops=ops)
        sys.modules["pytorch3d.ops"] = ops
        sys.path.insert(0, str(release))
        torch.Tensor.cuda = lambda self, *a, **k: self
        os.chdir(work)
        mods = {
            key: importlib.import_module(name)
            for key, name in (
                ("config", "utils.config"),
                ("construction", "graph.construction"),
                ("clustering", "graph.iterative_clustering"),
                ("post", "utils.post_process"),
                ("backprojection", "utils.mask_backprojection"),
            )
        }
        for module in mods.values():
            where = Path(module.__file__).resolve()
            if not where.is_relative_to(release):
                raise FidelityError(f"{module.__name__} was imported from {where}, not the clone")
        main = import_release_module(MAIN_NAME, release / "main.py")
        rel = Release(main=main, seen=seen, **mods)
        original = rel.construction.process_masks

        def recorded_process_masks(frame_list, global_frame_mask_list, pimm, boundary, *rest):
            out = original(frame_list, global_frame_mask_list, pimm, boundary, *rest)
            seen["global_frame_mask_list"] = list(global_frame_mask_list)
            seen["boundary_points"] = np.array(sorted(int(p) for p in boundary), np.int64)
            seen["visible_frames"] = out[0].detach().cpu().numpy().copy()
            seen["contained_masks"] = out[1].detach().cpu().numpy().copy()
            seen["undersegment_mask_ids"] = [int(i) for i in out[2]]
            return out

        rel.construction.process_masks = recorded_process_masks
        yield rel
    finally:
        os.chdir(saved[2])
        torch.Tensor.cuda = saved[0]
        sys.path[:] = saved[1]
        for name in [k for k in sys.modules if _ours(k)]:
            sys.modules.pop(name, None)
        sys.modules.update(saved_modules)


# ------------------------------------------------------------------ the scene both read
def build_source(args, work: Path):
    """The scene ``ovmap_release.py`` builds (``ovmap_release.build_source``): a synthetic one
    written in ScanNet's layout with simulated masks (``masks2d/``), or the user's
    ScanNet-format folder; every option of that script this one lacks at its default."""
    defaults = vars(ovmap_release.parse_args(["--release", str(args.release)]))
    return ovmap_release.build_source(argparse.Namespace(**{**defaults, **vars(args)}), work)


def experiment_available() -> tuple[bool, str]:
    """Whether this checkout has ``experiment=baseline_maskclustering`` and the pipeline
    class it names; and why not."""
    from ovmap.config import CONF_DIR

    if not (Path(CONF_DIR) / "experiment" / f"{EXPERIMENT}.yaml").is_file():
        return False, f"conf/experiment/{EXPERIMENT}.yaml does not exist in this checkout"
    try:
        from ovmap.pipeline import MaskClusteringPipeline  # noqa: F401
    except ImportError as exc:
        return False, f"ovmap.pipeline.MaskClusteringPipeline cannot be imported ({exc})"
    return True, ""


def compose_ours(source, args, with_experiment: bool):
    """``experiment=baseline_maskclustering`` on the source scene (the same frames as the
    release's folder: ``dataset.frame_stride``; the precomputed masks), the user's overrides
    last. Without the experiment, the loader alone (``dataset=scannet segmenter=precomputed``
    numbering the masks by ascending score, as the release's CropFormer export)."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    overrides = [f"experiment={EXPERIMENT}"] if with_experiment else []
    overrides += [
        "dataset=scannet",
        f"dataset.root={source.root}",
        f"dataset.scenes=[{source.name}]",
        f"dataset.frame_stride={source.frame_stride}",
        "segmenter=precomputed",
        f"segmenter.folder={source.masks_folder}",
        "pipeline.log_every=0",
    ]
    if not with_experiment:
        overrides.append("segmenter.id_order=ascending")
    overrides += list(args.override)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides), overrides


def release_mask_ids(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint8 mask image for the release from ovmap's label image (0 = none, 1..M), and
    the lookup release id → ovmap id. Ids are kept as they are when all fit in uint8 (the
    release reads its CropFormer PNGs as uint8); else the ids present are renumbered 1.. in
    their order (the release processes a frame's masks by ascending id, so the order, and
    with it every overwrite of a boundary point, stays the same).

    Raises:
        FidelityError: more than 255 masks with a pixel in one frame.

    Example:
        >>> ids, lut = release_mask_ids(np.array([[0, 4, 2], [4, 0, 300]]))
        >>> ids.tolist(), lut.tolist()
        ([[0, 2, 1], [2, 0, 3]], [0, 2, 4, 300])
        >>> release_mask_ids(np.array([[0, 7, 3]]))[0].tolist()
        [[0, 7, 3]]
    """
    labels = np.asarray(labels, dtype=np.int64)
    top = int(labels.max(initial=0))
    if top <= 255:
        return labels.astype(np.uint8), np.arange(top + 1, dtype=np.int64)
    present = np.unique(labels[labels > 0])
    if len(present) > 255:
        raise FidelityError(
            f"{len(present)} masks in one frame: the release's uint8 mask PNG holds at most 255"
        )
    lut = np.concatenate([[0], present]).astype(np.int64)
    back = np.zeros(top + 1, np.int64)
    back[present] = np.arange(1, len(present) + 1)
    return back[labels].astype(np.uint8), lut


@dataclass
class Layout:
    """The scene written in the release's layout (``write_release_layout``)."""

    work: Path  # the release's current folder
    name: str
    folder: Path  # <work>/data/scannet/processed/<name>
    frames: list  # per release frame id j: {"name": ovmap's frame name, "source": stem}
    luts: list  # per j: (K+1,) release mask id → ovmap label
    image_size: tuple  # (W, H) of the depth grid
    labels: list = field(default_factory=list)  # per j: (H, W) ovmap's labels on the depth grid


def write_release_layout(work: Path, source, scene, segmenter, release_configs: Path) -> Layout:
    """Writes ``scene`` (as ovmap's ``dataset=scannet`` loaded it from ``source``) in the
    release's ScanNet layout under ``work/data/scannet/processed/<name>/``: the source's own
    depth PNGs, pose and intrinsics files and mesh (symbolic links), colour on the depth grid,
    and ``output/mask/<j>.png`` with the labels ovmap's ``segmenter`` gives on the depth grid
    (``release_mask_ids``). Frame j is ovmap's frame at position j; ``configs`` links the
    clone's (``utils/config.py`` reads it relative to the current folder)."""
    from PIL import Image

    from ovmap.data.scannet import mesh_path
    from ovmap.stages.lift import labels_on_depth_grid

    folder = Path(work) / "data" / "scannet" / "processed" / scene.name
    for sub in ("color", "depth", "pose", "intrinsic", "output/mask"):
        (folder / sub).mkdir(parents=True, exist_ok=True)

    def link(dst: Path, src: Path) -> None:
        dst.unlink(missing_ok=True)
        dst.symlink_to(Path(src).resolve())

    link(folder / f"{scene.name}_vh_clean_2.ply", mesh_path(source.folder))
    for k in ("intrinsic_depth.txt", "intrinsic_color.txt"):
        if (source.folder / "intrinsic" / k).is_file():
            link(folder / "intrinsic" / k, source.folder / "intrinsic" / k)
    segmenter.prepare(scene)
    frames, luts, all_labels = [], [], []
    h, w = scene.frames[0].image_size
    for j in range(len(scene.frames)):
        frame = scene.frames[j]
        if tuple(frame.image_size) != (h, w):
            raise FidelityError(f"frame {frame.name}: depth {frame.image_size}, not {(h, w)}")
        stem = frame.name
        link(folder / "depth" / f"{j}.png", source.folder / "depth" / f"{stem}.png")
        link(folder / "pose" / f"{j}.txt", source.folder / "pose" / f"{stem}.txt")
        rgb = Image.fromarray(frame.rgb.cpu().numpy())
        if rgb.size != (w, h):  # read by no step of main.py; its folder is listed only
            rgb = rgb.resize((w, h), Image.NEAREST)
        rgb.save(folder / "color" / f"{j}.jpg", quality=95)
        labels = labels_on_depth_grid(segmenter(frame), frame).cpu().numpy()
        ids, lut = release_mask_ids(labels)
        Image.fromarray(ids).save(folder / "output" / "mask" / f"{j}.png")
        frames.append({"name": frame.name, "source": stem})
        luts.append(lut)
        all_labels.append(labels.astype(np.int64))
    configs = Path(work) / "configs"
    configs.unlink(missing_ok=True)
    configs.symlink_to(Path(release_configs).resolve())
    return Layout(Path(work), scene.name, folder, frames, luts, (w, h), all_labels)


# ------------------------------------------------------------------ the release
def release_args(rel: Release, name: str) -> argparse.Namespace:
    """The release's own ``get_args`` (``utils/config.py``: ``configs/scannet.json`` read
    into it) on ``main.py``'s command line for one scene."""
    argv = ["main.py", "--seq_name", name, "--seq_name_list", name, "--config", CONFIG]
    saved = sys.argv
    try:
        sys.argv = argv
        return rel.config.get_args()
    finally:
        sys.argv = saved


def release_dataset(rel: Release, args, image_size: tuple[int, int]):
    """``get_dataset(args)`` with its ``image_size`` set to the depth grid (W, H) when that
    is not ScanNet's 640×480."""
    dataset = rel.config.get_dataset(args)
    if tuple(image_size) != tuple(dataset.image_size):
        dataset.image_size = tuple(int(v) for v in image_size)
    return dataset


def check_inputs(rel: Release, args, layout: Layout, scene) -> dict:
    """What the release's dataset reads against ovmap's frames: largest differences of depth
    (metres), pose and intrinsics entries, scene points, and mask ids (mapped back)."""
    dataset = release_dataset(rel, args, layout.image_size)
    frame_list = dataset.get_frame_list(args.step)
    pts = np.asarray(dataset.get_scene_points())
    out = {
        "frame_list": [int(f) for f in frame_list],
        "points_max_diff": float(np.abs(pts - scene.points.double().numpy()).max()),
        "depth_max_diff": 0.0,
        "depth_pixels_differ": 0,
        "pose_max_diff": 0.0,
        "intrinsics_max_diff": 0.0,
        "mask_pixels_differ": 0,
        "image_size": list(dataset.image_size),
    }
    for j in frame_list:
        frame = scene.frames[int(j)]
        d_rel = dataset.get_depth(j)
        d_ours = frame.depth.cpu().numpy()
        diff = np.abs(d_rel.astype(np.float64) - d_ours.astype(np.float64))
        out["depth_max_diff"] = max(out["depth_max_diff"], float(diff.max()))
        out["depth_pixels_differ"] += int((d_rel != d_ours).sum())
        pose = dataset.get_extrinsic(j)
        out["pose_max_diff"] = max(
            out["pose_max_diff"],
            float(np.abs(pose - frame.cam_to_world.double().cpu().numpy()).max()),
        )
        k = dataset.get_intrinsics(j).intrinsic_matrix
        out["intrinsics_max_diff"] = max(
            out["intrinsics_max_diff"], float(np.abs(k - frame.K.double().cpu().numpy()).max())
        )
        seg = dataset.get_segmentation(j, align_with_depth=True)
        mapped = layout.luts[int(j)][seg.astype(np.int64)]
        out["mask_pixels_differ"] += int((mapped != layout.labels[int(j)]).sum())
    return out


def _key(frame_id, mask_id) -> tuple[int, int]:
    return int(frame_id), int(mask_id)


def run_release(release: Path, layout: Layout, scene, args) -> dict:
    """The release's three stages as ``main.py``'s ``main`` calls them (under
    ``torch.no_grad()``), what each gave, then ``main.main`` itself (unless
    ``--no-main-check``) and whether its exported objects equal the staged ones."""
    log = io.StringIO()
    out: dict = {}
    with _quiet(log, args.verbose), maskclustering_environment(release, layout.work) as rel:
        rargs = release_args(rel, layout.name)
        rargs.step = 1  # the frames are named 0..T-1 by ovmap's position
        out["config"] = {
            k: getattr(rargs, k)
            for k in (
                "mask_visible_threshold",
                "undersegment_filter_threshold",
                "view_consensus_threshold",
                "contained_threshold",
                "point_filter_threshold",
                "dataset",
                "step",
            )
        }
        out["inputs"] = check_inputs(rel, rargs, layout, scene)
        dataset = release_dataset(rel, rargs, layout.image_size)
        scene_points = dataset.get_scene_points()
        frame_list = dataset.get_frame_list(rargs.step)
        t0 = time.perf_counter()
        with torch.no_grad():
            nodes, thresholds, mask_point_clouds, point_frame_matrix = (
                rel.construction.mask_graph_construction(rargs, scene_points, frame_list, dataset)
            )
            t1 = time.perf_counter()
            initial = [[_key(*m) for m in node.mask_list] for node in nodes]
            final = rel.clustering.iterative_clustering(
                nodes, thresholds, rargs.view_consensus_threshold, rargs.debug
            )
            t2 = time.perf_counter()
            rel.post.post_process(
                dataset,
                final,
                mask_point_clouds,
                scene_points,
                point_frame_matrix,
                frame_list,
                rargs,
            )
        t3 = time.perf_counter()
        objects = _read_objects(layout, rargs)
        seen = rel.seen
        out.update(
            {
                "frame_list": [int(f) for f in frame_list],
                "claims": {
                    _key(*k.split("_")): np.array(sorted(int(p) for p in v), np.int64)
                    for k, v in mask_point_clouds.items()
                },
                "global_masks": [_key(*m) for m in seen["global_frame_mask_list"]],
                "boundary_points": seen["boundary_points"],
                "visible_frames": seen["visible_frames"],
                "contained_masks": seen["contained_masks"],
                "undersegmented": [
                    _key(*seen["global_frame_mask_list"][i]) for i in seen["undersegment_mask_ids"]
                ],
                "thresholds": [float(t) for t in thresholds],
                "initial_nodes": initial,
                "nodes": [[_key(*m) for m in node.mask_list] for node in final],
                "node_visible_frames": [
                    [int(c) for c in np.flatnonzero(node.visible_frame.cpu().numpy())]
                    for node in final
                ],
                "point_frame_matrix": np.asarray(point_frame_matrix, bool),
                "objects": objects,
                "ball_query_calls": seen["ball_query_calls"],
                "seconds": {
                    "graph_construction": round(t1 - t0, 1),
                    "iterative_clustering": round(t2 - t1, 1),
                    "post_process": round(t3 - t2, 1),
                },
            }
        )
        # a diagnostic: post_process once more with each node's points listed in ascending
        # scene order (ovmap's) in place of Python's set order (Node.get_point_cloud's list)
        node_cls = importlib.import_module("graph.node").Node
        listed = node_cls.get_point_cloud
        node_cls.get_point_cloud = lambda self, pts: listed(
            types.SimpleNamespace(point_ids=sorted(self.point_ids)), pts
        )
        try:
            with torch.no_grad():
                rel.post.post_process(
                    dataset,
                    final,
                    mask_point_clouds,
                    scene_points,
                    point_frame_matrix,
                    frame_list,
                    rargs,
                )
        finally:
            node_cls.get_point_cloud = listed
        out["objects_sorted_points"] = _read_objects(layout, rargs)
        if not args.no_main_check:  # main.py's main end to end: the same exports?
            rel.main.get_dataset = lambda a: release_dataset(rel, a, layout.image_size)
            t0 = time.perf_counter()
            rel.main.main(rargs)
            out["seconds"]["main"] = round(time.perf_counter() - t0, 1)
            again = _read_objects(layout, rargs)
            out["main_equals_stages"] = _same_objects(objects, again)
    out["log"] = log.getvalue()
    return out


def _read_objects(layout: Layout, rargs) -> dict:
    """The release's exports: ``data/prediction/<config>_class_agnostic/<scene>.npz``
    (``pred_masks`` (N, K), scores, classes) and ``output/object/<config>/object_dict.npy``
    (per object its point ids, mask list with coverage — sorted in place by coverage by
    ``find_represent_mask`` — and the top five)."""
    npz = layout.work / "data" / "prediction" / f"{rargs.config}_class_agnostic"
    with np.load(npz / f"{layout.name}.npz") as f:
        pred = {k: f[k].copy() for k in ("pred_masks", "pred_score", "pred_classes")}
    path = layout.folder / "output" / "object" / rargs.config / "object_dict.npy"
    object_dict = np.load(path, allow_pickle=True).item()  # this run's own file
    objects = []
    for i in range(len(object_dict)):
        o = object_dict[i]
        objects.append(
            {
                "point_ids": np.asarray(o["point_ids"], np.int64),
                "mask_list": [(int(f), int(m), float(c)) for f, m, c in o["mask_list"]],
                "repre_mask_list": [(int(f), int(m), float(c)) for f, m, c in o["repre_mask_list"]],
            }
        )
    return {"objects": objects, **pred}


def _same_objects(a: dict, b: dict) -> bool:
    if not np.array_equal(a["pred_masks"], b["pred_masks"]):
        return False
    return all(
        np.array_equal(x["point_ids"], y["point_ids"]) and x["mask_list"] == y["mask_list"]
        for x, y in zip(a["objects"], b["objects"])
    ) and len(a["objects"]) == len(b["objects"])


@contextlib.contextmanager
def _quiet(log: io.StringIO, verbose: bool):
    """The release's prints go to ``log`` (``--verbose``: to stderr)."""
    if verbose:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    else:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            yield


# ------------------------------------------------------------------ ovmap
def run_ours(cfg, scene, layout: Layout) -> dict:
    """``experiment=baseline_maskclustering`` end to end on the loaded scene; its
    ``pipeline.trace`` (``claims`` (frame index, mask id) → scene point ids, ``nodes`` lists
    of (frame index, mask id), ``objects`` scene point ids per object in output order) with the
    keys turned into the release's (frame j = ovmap's frame index; ovmap's mask id → the
    release's through the layout's lookup)."""
    from hydra.utils import instantiate

    t0 = time.perf_counter()
    pipeline = instantiate(cfg.pipeline)
    imap = pipeline.run(scene, instantiate(cfg.segmenter))
    seconds = round(time.perf_counter() - t0, 1)
    trace = getattr(pipeline, "trace", None)
    missing = [k for k in ("claims", "nodes", "objects") if not hasattr(trace, k)]
    out = {"seconds": seconds, "point_instance": imap.point_instance.cpu().numpy()}
    if missing:
        out["trace_missing"] = missing
        return out
    back = []
    for lut in layout.luts:
        inv = {int(o): r for r, o in enumerate(lut.tolist()) if r > 0}
        back.append(inv)

    def key(frame_mask) -> tuple[int, int]:
        f, m = (int(v) for v in frame_mask)
        return f, back[f].get(m, -m)  # -m: an id the release's image does not hold

    out["claims"] = {
        key(k): np.unique(np.asarray(torch.as_tensor(v).cpu(), np.int64))
        for k, v in trace.claims.items()
    }
    out["nodes"] = [[key(m) for m in node] for node in trace.nodes]
    out["objects"] = [np.asarray(torch.as_tensor(o).cpu(), np.int64) for o in trace.objects]
    return out


# ------------------------------------------------------------------ scores and comparisons
def class_agnostic_ap(objects: list[np.ndarray], gt: np.ndarray, name: str) -> dict:
    """Class-agnostic AP / AP50 / AP25 (fractions) of possibly overlapping objects (scene
    point ids each) by ovmap's evaluator, every prediction scored 1.0 (as the release's
    export): ``ovmap.compare.scene_ap`` with masks in place of one id per point."""
    from eval import EvalScene, evaluate, get_benchmark

    n = len(gt)
    masks = np.zeros((len(objects), n), dtype=bool)
    for k, ids in enumerate(objects):
        masks[k, np.asarray(ids, np.int64)] = True
    scene = EvalScene(
        name,
        np.asarray(gt, np.int64),
        masks,
        np.zeros(len(objects), np.int64),
        np.ones(len(objects)),
    )
    summary = evaluate([scene], get_benchmark("class_agnostic", "scannet200")).summary()
    return {k: float(summary[k]) for k in ("ap", "ap50", "ap25")}


def jaccard(a: np.ndarray, b: np.ndarray) -> float:
    """|a ∩ b| / |a ∪ b| of two id arrays (1.0 when both are empty).

    Example:
        >>> jaccard(np.array([1, 2, 3]), np.array([2, 3, 4]))
        0.5
    """
    union = np.union1d(a, b).size
    return 1.0 if union == 0 else np.intersect1d(a, b).size / union


def first_object_labels(objects: list[np.ndarray], n: int) -> np.ndarray:
    """(n,) the first object (output order) holding each point, -1 none: one label per point
    for an ARI of overlapping objects.

    Example:
        >>> first_object_labels([np.array([0, 1]), np.array([1, 2])], 4).tolist()
        [0, 0, 1, -1]
    """
    out = np.full(n, -1, np.int64)
    for k in range(len(objects) - 1, -1, -1):
        out[np.asarray(objects[k], np.int64)] = k
    return out


def node_labels(nodes: list[list[tuple]], keys: list[tuple]) -> np.ndarray:
    """The node index of each mask key (-1: in no node)."""
    of = {m: k for k, node in enumerate(nodes) for m in node}
    return np.array([of.get(k, -1) for k in keys], np.int64)


def object_matches(rel: list[np.ndarray], ours: list[np.ndarray]) -> dict:
    """Objects side by side: how many are the same point set at the same output position,
    whether the two are the same sets in any order, each release object's best Jaccard among
    ours (mean, min) and the points in only one of it and its best match (summed).

    Example:
        >>> m = object_matches([np.array([1, 2]), np.array([3, 4])], [np.array([4]), np.array([1, 2])])
        >>> m["identical_in_order"], m["same_set"], m["best_jaccard_min"], m["points_differ"]
        (0, False, 0.5, 1)
    """
    rel = [np.unique(x) for x in rel]
    ours = [np.unique(y) for y in ours]
    same = sum(np.array_equal(x, y) for x, y in zip(rel, ours))  # position by position
    best, differ = [], 0
    for x in rel:
        scores = [jaccard(x, y) for y in ours]
        k = int(np.argmax(scores)) if scores else -1
        best.append(scores[k] if scores else 0.0)
        differ += int(np.setxor1d(x, ours[k]).size) if scores else x.size
    return {
        "identical_in_order": int(same),
        "identical": len(rel) == len(ours) == same,
        "same_set": sorted(map(tuple, map(np.ndarray.tolist, rel)))
        == sorted(map(tuple, map(np.ndarray.tolist, ours))),
        "best_jaccard_mean": float(np.mean(best)) if best else float("nan"),
        "best_jaccard_min": float(np.min(best)) if best else float("nan"),
        "points_differ": differ,
    }


def compare(rel: dict, ours: dict, layout: Layout, n: int) -> dict:
    """Per frame the masks kept and their claims' Jaccard; the node partition of the masks
    both keep in a node (ARI); the objects (ARI over points of ``first_object_labels``)."""
    frames = []
    for j in rel["frame_list"]:
        r = {m: v for (f, m), v in rel["claims"].items() if f == j}
        o = {m: v for (f, m), v in ours["claims"].items() if f == j}
        both = sorted(set(r) & set(o))
        jac = [jaccard(r[m], o[m]) for m in both]
        frames.append(
            {
                "frame": j,
                "masks_in_image": int((np.unique(layout.labels[j]) > 0).sum()),
                "release_kept": sorted(r),
                "ours_kept": sorted(o),
                "both": len(both),
                "jaccard_mean": float(np.mean(jac)) if jac else float("nan"),
                "jaccard_min": float(np.min(jac)) if jac else float("nan"),
                "identical_claims": int(sum(np.array_equal(r[m], o[m]) for m in both)),
            }
        )
    rel_in = {m for node in rel["nodes"] for m in node}
    ours_in = {m for node in ours["nodes"] for m in node}
    common = sorted(rel_in & ours_in)
    a, b = node_labels(rel["nodes"], common), node_labels(ours["nodes"], common)
    rel_objects = [o["point_ids"] for o in rel["objects"]["objects"]]
    sorted_objects = [o["point_ids"] for o in rel["objects_sorted_points"]["objects"]]
    ra, oa = first_object_labels(rel_objects, n), first_object_labels(ours["objects"], n)
    return {
        "frames": frames,
        "masks_kept": {
            "release": len(rel["claims"]),
            "ours": len(ours["claims"]),
            "both": sum(f["both"] for f in frames),
            "identical_claims": sum(f["identical_claims"] for f in frames),
        },
        "nodes": {
            "release": len(rel["nodes"]),
            "ours": len(ours["nodes"]),
            "release_multi": sum(len(x) >= 2 for x in rel["nodes"]),
            "ours_multi": sum(len(x) >= 2 for x in ours["nodes"]),
            "masks_in_nodes_both": len(common),
            "masks_in_release_nodes_only": len(rel_in - ours_in),
            "masks_in_ours_nodes_only": len(ours_in - rel_in),
            "ari": adjusted_rand_index(a, b) if common else float("nan"),
            "same_partition": bool(common) and same_partition(a, b),
            "same_nodes_in_order": [set(x) for x in rel["nodes"]]
            == [set(x) for x in ours["nodes"]],
        },
        "objects": {
            "release": len(rel_objects),
            "ours": len(ours["objects"]),
            "ari_points": adjusted_rand_index(ra, oa),
            **object_matches(rel_objects, ours["objects"]),
        },
        "objects_sorted_points": {
            "release": len(sorted_objects),
            **object_matches(sorted_objects, ours["objects"]),
        },
    }


# ------------------------------------------------------------------ saving
def _pack(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated int64 arrays and their (K + 1,) offsets."""
    sizes = [len(a) for a in arrays]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    flat = np.concatenate(arrays).astype(np.int64) if arrays else np.zeros(0, np.int64)
    return flat, offsets


def save_results(out: Path, name: str, record: dict, rel: dict, ours: dict | None) -> list[Path]:
    """``<out>/<scene>.json`` (everything but point ids) and ``<out>/<scene>.npz`` (the
    release's claims, objects, the diagnostic's objects, node lists, boundary points,
    ``visible_frames``, point-frame matrix and predicted masks (bit-packed); ovmap's claims and
    objects when it ran): id lists packed as ``*_points`` + ``*_offsets``."""
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rel["claims"])
    claim_points, claim_offsets = _pack([rel["claims"][k] for k in keys])
    objs = rel["objects"]["objects"]
    obj_points, obj_offsets = _pack([o["point_ids"] for o in objs])
    sorted_points, sorted_offsets = _pack(
        [o["point_ids"] for o in rel["objects_sorted_points"]["objects"]]
    )
    node_keys, node_offsets = _pack([np.array(node, np.int64).reshape(-1) for node in rel["nodes"]])
    arrays = {
        "release_claim_keys": np.array(keys, np.int64).reshape(-1, 2),
        "release_claim_points": claim_points,
        "release_claim_offsets": claim_offsets,
        "release_object_points": obj_points,
        "release_object_offsets": obj_offsets,
        "release_sorted_points_object_points": sorted_points,
        "release_sorted_points_object_offsets": sorted_offsets,
        "release_node_keys": node_keys.reshape(-1, 2),
        "release_node_offsets": node_offsets // 2,
        "release_boundary_points": rel["boundary_points"],
        "release_point_frame_matrix_bits": np.packbits(rel["point_frame_matrix"], axis=0),
        "release_point_frame_matrix_shape": np.array(rel["point_frame_matrix"].shape),
        "release_visible_frames": rel["visible_frames"],
        "release_pred_masks": np.packbits(rel["objects"]["pred_masks"], axis=0),
    }
    if ours is not None and "claims" in ours:
        okeys = list(ours["claims"])
        cp, co = _pack([ours["claims"][k] for k in okeys])
        op, oo = _pack(ours["objects"])
        arrays |= {
            "ours_claim_keys": np.array(okeys, np.int64).reshape(-1, 2),
            "ours_claim_points": cp,
            "ours_claim_offsets": co,
            "ours_object_points": op,
            "ours_object_offsets": oo,
        }
    npz, js = out / f"{name}.npz", out / f"{name}.json"
    np.savez_compressed(npz, **arrays)
    js.write_text(json.dumps(_jsonable(record), indent=1))
    return [js, npz]


def release_record(rel: dict, layout: Layout) -> dict:
    """The release's results as JSON (point ids as counts; the ids are in the NPZ)."""
    per_frame = []
    for j in rel["frame_list"]:
        kept = [(m, len(v)) for (f, m), v in rel["claims"].items() if f == j]
        present = np.unique(layout.labels[j])
        per_frame.append(
            {
                "frame": j,
                "ovmap_frame": layout.frames[j]["name"],
                "masks_in_image": [int(layout.luts[j].tolist().index(v)) for v in present if v],
                "kept": [m for m, _ in kept],
                "claimed_points": [c for _, c in kept],
            }
        )
    objs = rel["objects"]["objects"]
    return {
        "config": rel["config"],
        "inputs": rel["inputs"],
        "frames": per_frame,
        "masks_kept": len(rel["claims"]),
        "boundary_points": len(rel["boundary_points"]),
        "undersegmented": rel["undersegmented"],
        "thresholds": rel["thresholds"],
        "initial_nodes": len(rel["initial_nodes"]),
        "nodes": rel["nodes"],
        "node_visible_frames": rel["node_visible_frames"],
        "objects": [
            {
                "points": len(o["point_ids"]),
                "mask_list": o["mask_list"],
                "repre_mask_list": o["repre_mask_list"],
            }
            for o in objs
        ],
        "objects_sorted_points": [
            len(o["point_ids"]) for o in rel["objects_sorted_points"]["objects"]
        ],
        "ball_query_calls": rel["ball_query_calls"],
        "main_equals_stages": rel.get("main_equals_stages"),
        "seconds": rel["seconds"],
    }


# ------------------------------------------------------------------ printing
def _ap(a) -> str:
    if a is None:
        return "- (no GT)"
    return f"{100 * a['ap']:.1f} / {100 * a['ap50']:.1f} / {100 * a['ap25']:.1f}"


def _f(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.4f}"


def print_release(rel: dict, layout: Layout, ap: dict | None) -> None:
    inp = rel["inputs"]
    print(
        f"inputs the release's dataset reads vs ovmap's frames: depth max diff "
        f"{inp['depth_max_diff']:.1e} m ({inp['depth_pixels_differ']} pixels differ), pose "
        f"{inp['pose_max_diff']:.1e}, intrinsics {inp['intrinsics_max_diff']:.1e}, scene "
        f"points {inp['points_max_diff']:.1e} m, mask pixels differing "
        f"{inp['mask_pixels_differ']}; image_size {tuple(inp['image_size'])}"
    )
    masks_in = sum(int((np.unique(lab) > 0).sum()) for lab in layout.labels)
    objs = rel["objects"]["objects"]
    multi = sum(len(node) >= 2 for node in rel["nodes"])
    print(
        f"release: {len(rel['frame_list'])} frames, {masks_in} masks in the images, "
        f"{len(rel['claims'])} kept (ball-query claims), {len(rel['boundary_points'])} "
        f"boundary points, {len(rel['undersegmented'])} under-segmented masks, "
        f"{len(rel['initial_nodes'])} initial nodes -> {len(rel['nodes'])} final "
        f"({multi} with >= 2 masks) -> {len(objs)} objects"
    )
    print(f"observer thresholds: {[round(t, 2) for t in rel['thresholds']]}")
    print(f"release's class-agnostic AP / AP50 / AP25: {_ap(ap)}")
    if rel.get("main_equals_stages") is not None:
        print(f"check: main.py's main exports the same objects: {rel['main_equals_stages']}")


def print_comparison(result: dict, aps: dict) -> None:
    cols = ("frame", "masks", "kept release", "kept ours", "both", "identical claims")
    cols += ("Jaccard mean", "Jaccard min")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for f in result["frames"]:
        cells = [
            str(f["frame"]),
            str(f["masks_in_image"]),
            str(len(f["release_kept"])),
            str(len(f["ours_kept"])),
            str(f["both"]),
            str(f["identical_claims"]),
            _f(f["jaccard_mean"]),
            _f(f["jaccard_min"]),
        ]
        print("| " + " | ".join(cells) + " |")
    mk, nd, ob = result["masks_kept"], result["nodes"], result["objects"]
    print(
        f"masks kept: release {mk['release']}, ours {mk['ours']}, both {mk['both']} "
        f"({mk['identical_claims']} with identical claims)"
    )
    print(
        f"nodes: release {nd['release']} ({nd['release_multi']} with >= 2 masks), ours "
        f"{nd['ours']} ({nd['ours_multi']}); over the {nd['masks_in_nodes_both']} masks in a "
        f"node on both sides ARI {_f(nd['ari'])}, same partition {nd['same_partition']}; in a "
        f"node of the release only {nd['masks_in_release_nodes_only']}, of ours only "
        f"{nd['masks_in_ours_nodes_only']}; the same nodes in the same order "
        f"{nd['same_nodes_in_order']}"
    )
    print(
        f"objects: release {ob['release']}, ours {ob['ours']}, {ob['identical_in_order']} the "
        f"same points at the same position, the same objects in any order {ob['same_set']}; "
        f"best Jaccard per release object mean {_f(ob['best_jaccard_mean'])} min "
        f"{_f(ob['best_jaccard_min'])} ({ob['points_differ']} points in one of a pair only); "
        f"ARI over points (first object holding each) {_f(ob['ari_points'])}"
    )
    so = result["objects_sorted_points"]
    print(
        f"  (diagnostic) the release's post_process with each node's points in ascending order "
        f"(ours' order, not Python's set order): {so['release']} objects, "
        f"{so['identical_in_order']} the same as ours at the same position, the same in any "
        f"order {so['same_set']}, {so['points_differ']} points in one of a pair only"
    )
    for who in ("release", "ours"):
        print(f"class-agnostic AP / AP50 / AP25 ({who}): {_ap(aps.get(who))}")


# ------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--release", type=Path, required=True, help="your clone of MaskClustering")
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
        help="every n-th frame (ovmap's dataset.frame_stride; the release reads the same "
        "frames); default 1 for synthetic scenes, 10 for --scannet-format",
    )
    p.add_argument(
        "--exact-pose-text",
        action="store_true",
        help="synthetic scenes: pose and intrinsics files with 17 digits of their float32 "
        "values, so the release's float64 parse gives the values ovmap's loader keeps",
    )
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, default=None, help="folder for <scene>.json / .npz")
    p.add_argument("--work", type=Path, default=None, help="keep the working folder here")
    p.add_argument("--verbose", action="store_true", help="show the release's own prints")
    p.add_argument(
        "--no-main-check", action="store_true", help="skip main.py's main end to end (a check)"
    )
    p.add_argument(
        "--ball-fma",
        action="store_true",
        help="the ball query's squared distance fused as nvcc may fuse it (fma)",
    )
    args = p.parse_args(argv)
    if args.frame_stride is None:
        args.frame_stride = 10 if args.scannet_format is not None else 1
    if args.frame_stride < 1:
        p.error(f"--frame-stride must be >= 1; got {args.frame_stride}")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    release = args.release.resolve()
    if not (release / "graph" / "construction.py").is_file():
        raise SystemExit(
            f"{release} has no graph/construction.py: give --release your clone of "
            "PKU-EPIC/MaskClustering"
        )
    own_work = args.work is None
    work = Path(tempfile.mkdtemp(prefix="mc_fidelity_")) if own_work else args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    try:
        check_mc_modules()
        return _main(args, release, work)
    except FidelityError as exc:
        raise SystemExit(str(exc)) from None
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def _main(args, release: Path, work: Path) -> dict:
    from hydra.utils import instantiate

    fidelity_common.FUSED_D2 = bool(args.ball_fma)
    source = build_source(args, work)
    has_experiment, why_not = experiment_available()
    cfg, overrides = compose_ours(source, args, has_experiment)
    scene = instantiate(cfg.dataset).load_scene(source.name)
    layout_root = work / "release"
    layout_root.mkdir(parents=True, exist_ok=True)
    layout = write_release_layout(
        layout_root, source, scene, instantiate(cfg.segmenter), release / "configs"
    )
    n = scene.num_points
    gt = scene.gt.instance_ids.cpu().numpy() if scene.gt is not None else None
    rel = run_release(release, layout, scene, args)
    rel_objects = [o["point_ids"] for o in rel["objects"]["objects"]]
    aps = {"release": class_agnostic_ap(rel_objects, gt, scene.name) if gt is not None else None}
    header = [
        f"scene {source.name} ({source.built or source.folder}); {len(scene.frames)} frames "
        f"(ovmap's dataset.frame_stride {source.frame_stride}; the release's frames 0..T-1, "
        f"step 1), {n} points",
        f"release: {release} ({_git_head(release)}), configs/{CONFIG}.json "
        f"{ {k: v for k, v in rel['config'].items() if k != 'dataset'} }, ball query on the "
        f"CPU ({'fused (--ball-fma)' if args.ball_fma else 'unfused'} float32 d2)",
        f"ours: {' '.join(overrides)}"
        + ("" if has_experiment else f"  [the loader only: {why_not}]"),
    ]
    for line in header:
        print(line)
    print()
    print_release(rel, layout, aps["release"])
    ours = None
    result = None
    if has_experiment:
        ours = run_ours(cfg, scene, layout)
        if "trace_missing" in ours:
            print(
                f"\nours ran ({ours['seconds']} s) but its pipeline.trace lacks "
                f"{ours['trace_missing']}: nothing to compare stage by stage"
            )
        else:
            aps["ours"] = (
                class_agnostic_ap(ours["objects"], gt, scene.name) if gt is not None else None
            )
            result = compare(rel, ours, layout, n)
            print()
            print_comparison(result, aps)
    else:
        print(f"\nours: not run ({why_not})")
    record = {
        "scene": {"name": source.name, "folder": str(source.folder), **source.built},
        "frames": [f["name"] for f in layout.frames],
        "frame_stride": source.frame_stride,
        "points": n,
        "release_path": str(release),
        "release_commit": _git_head(release),
        "ball_query_d2": "fused (--ball-fma)" if args.ball_fma else "unfused",
        "ours_overrides": overrides,
        "ours_ran": ours is not None and "claims" in ours,
        "ours_not_run": None if has_experiment else why_not,
        "ap": aps,
        "release": release_record(rel, layout),
        "comparison": result,
        "ours_seconds": None if ours is None else ours["seconds"],
    }
    if args.out is not None:
        paths = save_results(args.out, scene.name, record, rel, ours)
        print(f"\nwrote {', '.join(str(p) for p in paths)}")
    return record


if __name__ == "__main__":
    main()
