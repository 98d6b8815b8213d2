"""Class-agnostic AP of OV-MAP (paper and released settings), SAM3D as released, the ablations and the
paper-vs-release switches, side by side, on generated scenes — in memory or written in ScanNet's
layout and read back through ``dataset=scannet segmenter=precomputed``.

Each scene's frames and simulated masks (default noise, sensor artefacts on) are made once, so every
configuration sees exactly the same inputs: in memory through a frame cache, or (``--format
scannet``) as a ScanNet scene folder whose colour is 2× the depth size (like ScanNet's
1296×968 / 640×480) with the masks as precomputed 16-bit PNGs at colour resolution. Prints
markdown tables (AP, AP50, AP25 and seconds per scene) and writes JSON + markdown to
``experiments/results/``.

    .venv/bin/python experiments/synthetic_quality.py --preset default --seeds 0 1 2
    .venv/bin/python experiments/synthetic_quality.py --format scannet --preset default --seeds 0 1

The scenes' mesh and the masks' error model are the job's defaults (``--mesh reconstructed
--errors consistent``, issue 26); ``--mesh exact --errors iid`` gives the scenes before it.
Results go to ``quality_<format>_<preset>[_<mesh>_<errors>]`` (no suffix for exact / iid), or
``--stem``'s name (the held-out seeds: ``--seeds 3 4 5 --no-sweep --stem ..._heldout``).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from eval import EvalScene, evaluate, get_benchmark  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.data.scannet import ScanNetDataset  # noqa: E402
from ovmap.job import eval_scene_of  # noqa: E402
from ovmap.segment2d import PrecomputedSegmenter, with_id_order  # noqa: E402
from ovmap.segment2d.frame_cache import CachedFrameSource, FrameCacheSegmenter, write_frame_cache  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.testing import upscale_color, write_scannet_scene  # noqa: E402
from ovmap.testing.writers import write_scene_masks  # noqa: E402

# name → (Hydra overrides, what the row is)
CONFIGS: dict[str, tuple[list[str], str]] = {
    "ovmap_paper": (
        ["experiment=ovmap_paper"],
        "the paper as written, the release where it is silent (issue 27: unproject lift with "
        "the released cleanup, eq. 1 depth, kNN-80 post)",
    ),
    "ovmap_reference": (["experiment=ovmap_reference"], "the released code's settings"),
    "ovmap_plus": (
        ["experiment=ovmap_plus"],
        "ovmap's own choices (projection lift, DBSCAN post, OR 0.1, support_retention scores)",
    ),
    "plus_paper_lift": (
        ["experiment=ovmap_plus", "lift=unproject_released"],
        "ovmap_plus with the paper's lift (unproject + the released cleanup)",
    ),
    "plus_paper_lift_post": (
        [
            "experiment=ovmap_plus",
            "lift=unproject_released",
            "postprocess.dbscan_eps=null",
            "postprocess.knn_smoothing_k=80",
            "postprocess.knn_rule=released",
        ],
        "ovmap_plus with the paper's lift and post-processing (kNN-80, no DBSCAN split)",
    ),
    "plus_release_post": (
        [
            "experiment=ovmap_plus",
            "postprocess.dbscan_eps=null",
            "postprocess.knn_smoothing_k=80",
            "postprocess.knn_rule=released",
        ],
        "ovmap_plus with the paper's post-processing (kNN-80, no DBSCAN split)",
    ),
    "baseline_sam3d": (["experiment=baseline_sam3d"], "SAM3D as released (no ensemble)"),
    "baseline_sam3d_ensemble": (
        ["experiment=baseline_sam3d_ensemble"],
        "SAM3D as released with its superpoint ensemble",
    ),
    "baseline_maskclustering": (
        ["experiment=baseline_maskclustering"],
        "MaskClustering as released, the map (a point in several objects to the smallest)",
    ),
    "baseline_maskclustering_objects": (
        ["experiment=baseline_maskclustering"],
        "MaskClustering as released, its objects as it scores them (they may overlap)",
    ),
    "ovmap_with_sam3d_ratio": (
        ["experiment=ovmap_with_sam3d_ratio"],
        "OV-MAP's tree and matching with SAM3D's min-ratio >= 0.5",
    ),
    "lift_unproject": (
        ["experiment=ovmap_paper", "lift=unproject"],
        "ovmap_paper with the bare unprojection: no per-frame cleanup, float32",
    ),
    "lift_projection": (
        ["experiment=ovmap_paper", "lift=projection"],
        "ovmap_paper with our lift: P projected, depth test 3 cm",
    ),
    "depth_fill_holes": (
        ["experiment=ovmap_paper", "depth.rule=fill_holes"],
        "the released depth rule: synthetic only where raw is 0",
    ),
    "abl_no_superpoints": (["experiment=abl_no_superpoints"], "every point votes alone"),
    "abl_depth_raw": (["experiment=abl_depth_raw"], "paper Table III: raw depth"),
    "abl_depth_synthetic": (["experiment=abl_depth_synthetic"], "paper Table III: synthetic"),
    "reference_depth_raw": (
        ["experiment=ovmap_reference", "depth=raw"],
        "Table III under ovmap_reference: raw depth",
    ),
    "reference_depth_synthetic": (
        ["experiment=ovmap_reference", "depth=synthetic"],
        "Table III under ovmap_reference: synthetic depth (the release's source)",
    ),
    "frame_baseline": (["experiment=frame_baseline"], "each frame's masks, no merging"),
}
THRESHOLDS = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides)


NOISE = [1.0]
"""The masks' noise (``segmenter.noise``; ``--noise 0`` = perfect masks), set by ``main``."""


def _segmenter(errors: str):
    overrides = [f"segmenter.errors={errors}", f"segmenter.noise={NOISE[0]}"]
    return instantiate(_compose(overrides).segmenter)


def _synthetic_scenes(preset: str, seeds: list[int], cache_root: Path, mesh: str, errors: str):
    """(scene, segmenter) pairs read from a frame cache (the masks simulated once)."""
    segmenter = _segmenter(errors)
    out = []
    for seed in seeds:
        scene = make_synthetic_scene(preset, seed=seed, mesh=mesh)
        key = hashlib.sha1(segmenter.cache_key().encode()).hexdigest()[:10]
        folder = cache_root / f"{scene.name}_{mesh}_{key}"
        if not (folder / "meta.json").is_file():
            t0 = time.perf_counter()
            write_frame_cache(scene, folder, segmenter)
            print(
                f"cached {scene.name}: {len(scene.frames)} frames in {time.perf_counter() - t0:.1f} s"
            )
        out.append(
            (
                dataclasses.replace(scene, frames=CachedFrameSource(folder)),
                FrameCacheSegmenter(folder),
            )
        )
    return out


def _scannet_scenes(preset: str, seeds: list[int], cache_root: Path, mesh: str, errors: str):
    """(scene, segmenter) pairs read back through ScanNetDataset and PrecomputedSegmenter from a
    ScanNet-layout root (colour 2× depth; masks as 16-bit PNGs at colour resolution)."""
    segmenter = _segmenter(errors)
    key = hashlib.sha1(segmenter.cache_key().encode()).hexdigest()[:10]
    root = cache_root / f"scannet_{preset}_{mesh}_{key}"
    names = []
    for seed in seeds:
        scene = make_synthetic_scene(preset, seed=seed, mesh=mesh)
        names.append(scene.name)
        folder = root / "scans" / scene.name
        if (folder / "masks2d" / "done").is_file():
            continue
        t0 = time.perf_counter()
        big = upscale_color(scene, 2)
        write_scannet_scene(big, root)
        write_scene_masks(big, folder, segmenter)
        (folder / "masks2d" / "done").write_text("")
        print(
            f"wrote {scene.name} (ScanNet layout): {len(big.frames)} frames in {time.perf_counter() - t0:.1f} s"
        )
    data = ScanNetDataset(str(root), scenes=names, frame_stride=1)
    masks = PrecomputedSegmenter(root=str(root / "scans"))
    return [(data.load_scene(n), masks) for n in names]


def objects_scene(imap, objects, gt_ids) -> EvalScene:
    """The evaluator's view of MaskClustering's objects as the release writes them: one
    (possibly overlapping) boolean mask each, every score 1.0."""
    masks = np.zeros((len(objects), gt_ids.shape[0]), dtype=bool)
    for i, ids in enumerate(objects):
        masks[i, ids] = True
    k = len(objects)
    return EvalScene(imap.scene_name, gt_ids.numpy(), masks, np.zeros(k, np.int64), np.ones(k))


def score(overrides: list[str], scenes, objects: bool = False) -> dict:
    """Class-agnostic AP of one configuration over the scenes, and seconds per scene;
    ``objects``: MaskClustering's objects as they are (``pipeline.trace``), not its map."""
    cfg = _compose(overrides)
    pipeline = instantiate(cfg.pipeline)
    t0 = time.perf_counter()

    def gen():
        for scene, segmenter in scenes:  # the cached masks in the config's id order
            imap = pipeline.run(scene, with_id_order(segmenter, cfg.segmenter.id_order))
            if objects:
                yield objects_scene(imap, pipeline.trace.objects, scene.gt.instance_ids)
            else:
                yield eval_scene_of(imap, scene.gt.instance_ids, cfg.eval.uniform_scores)

    result = evaluate(gen(), get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)).summary()
    return {
        "ap": result["ap"],
        "ap50": result["ap50"],
        "ap25": result["ap25"],
        "seconds_per_scene": round((time.perf_counter() - t0) / len(scenes), 1),
    }


def _row(name: str, m: dict, what: str = "") -> str:
    cells = [name, f"{100 * m['ap']:.1f}", f"{100 * m['ap50']:.1f}", f"{100 * m['ap25']:.1f}"]
    cells.append(f"{m['seconds_per_scene']:.1f}")
    if what:
        cells.append(what)
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--format", choices=["synthetic", "scannet"], default="synthetic")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument(
        "--cache", type=Path, default=Path(tempfile.gettempdir()) / "ovmap_quality_cache"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--no-sweep", action="store_true")
    parser.add_argument("--stem", default=None, help="results file name (default below)")
    parser.add_argument("--mesh", default="reconstructed", choices=("reconstructed", "exact"))
    parser.add_argument("--errors", default="consistent", choices=("consistent", "iid"))
    parser.add_argument("--noise", type=float, default=1.0, help="segmenter.noise; 0 = perfect")
    args = parser.parse_args()
    NOISE[0] = args.noise
    register_configs()
    make = _synthetic_scenes if args.format == "synthetic" else _scannet_scenes
    scenes = make(args.preset, args.seeds, args.cache, args.mesh, args.errors)
    results = {
        "preset": args.preset,
        "seeds": args.seeds,
        "format": args.format,
        "mesh": args.mesh,
        "errors": args.errors,
        "noise": args.noise,
        "configs": {},
        "merge_threshold": {},
    }
    source = (
        "in memory"
        if args.format == "synthetic"
        else "ScanNet layout, `dataset=scannet segmenter=precomputed`"
    )
    lines = [
        f"Synthetic `{args.preset}` scenes, seeds {args.seeds}, {source}, "
        f"`dataset.mesh={args.mesh}`, `segmenter.errors={args.errors}`"
        + ("" if args.noise == 1.0 else f", `segmenter.noise={args.noise}`")
        + "; class-agnostic AP (%), "
        "every prediction scored 1.0.",
        "",
        "| config | AP | AP50 | AP25 | s / scene | what |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name in args.configs:
        overrides, what = CONFIGS[name]
        m = score(overrides, scenes, objects=name.endswith("_objects"))
        results["configs"][name] = {**m, "overrides": overrides}
        lines.append(_row(name, m, what))
        print(lines[-1], flush=True)
    if not args.no_sweep:
        lines += [
            "",
            "OR-threshold sweep (`experiment=ovmap_paper sweep=merge_threshold`):",
            "",
            "| threshold | AP | AP50 | AP25 | s / scene |",
            "| --- | --- | --- | --- | --- |",
        ]
        for t in THRESHOLDS:
            m = score(["experiment=ovmap_paper", f"merge.threshold={t}"], scenes)
            results["merge_threshold"][str(t)] = m
            lines.append(_row(str(t), m))
            print(lines[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = f"quality_{args.format}_{args.preset}"
    if (args.mesh, args.errors) != ("exact", "iid"):
        stem += f"_{args.mesh}_{args.errors}"
    if args.noise != 1.0:
        stem += f"_noise{args.noise:g}"
    stem = args.stem or stem
    (args.out / f"{stem}.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
