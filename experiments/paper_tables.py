"""The paper's tables, one command each: runs the experiment over a dataset root and prints the table
in the paper's layout (markdown) beside the paper's own numbers, and writes a CSV.

    # Table I: ScanNet200 (AP, AP50, AP25, head, common, tail)
    .venv/bin/python experiments/paper_tables.py 1 --root /data/scannet -- segmenter=precomputed \\
        segmenter.root=/data/cropformer embed.encoder.checkpoint=/weights/vit-h-14.bin
    # Table II: Replica (AP, AP50, AP25)
    .venv/bin/python experiments/paper_tables.py 2 --root /data/replica -- segmenter=precomputed
    # Table III: depth ablation on ScanNet200 (raw / synthetic / supplemented)
    .venv/bin/python experiments/paper_tables.py 3 --root /data/scannet -- segmenter=precomputed

    # Table I measured without CLIP weights: the simulated encoder on the synthetic scenes
    .venv/bin/python experiments/paper_tables.py 1 --simulated
    .venv/bin/python experiments/paper_tables.py 1 --simulated --scenes scannet_format --seeds 0

``--simulated`` (Table I only) needs no dataset: it runs the paper's pipeline (``experiment=
ovmap_paper``) on the synthetic scenes (``--scenes synthetic``, the default preset, ``--seeds``) or
on the ScanNet-format scenes of ``benchmarks/bench_pipeline.py`` (``--scenes scannet_format``,
150 frames each, written once under ``--scene-root``), with ``embed=simulated``: features made
from the scene's ground truth (``ovmap.embed.simulated``), **not CLIP**. Its rows compare the
view policies (the paper's best view with its three crops, OpenMask3D's top-k extractor) and the
three ``eval.semantic_score`` rankings with each other; beside the paper's numbers they show
the layout, not a comparable result.

Tables I and III get one row (Table III: three) for each of ``--experiments`` (default
``ovmap_paper ovmap_reference baseline_sam3d baseline_maskclustering ovmap_plus``).

Everything after ``--`` is passed to the job as Hydra overrides (mask source, CLIP weights,
``dataset.scenes=[...]`` for a subset). Each run's folder (metrics.json, maps, pictures) lands under
``--runs`` (default ``--out``; with ``--simulated`` a temporary folder); the table is printed and
written as ``table<N>.md`` and ``table<N>.csv`` under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# The paper's numbers (OV-MAP, IROS 2024), in percent.
PAPER = {
    1: {
        "columns": ["ap", "ap50", "ap25", "head", "common", "tail"],
        "rows": {
            "Mask3D (supervised)": [26.9, 36.2, 41.4, 39.8, 21.7, 17.9],
            "OpenMask3D": [15.4, 19.9, 23.1, 17.1, 14.1, 14.9],
            "OpenScene": [6.6, 10.2, 14.8, 7.2, 5.8, 6.9],
            "SAM3D": [8.4, 13.1, 18.7, 9.3, 7.0, 9.1],
            "OV-MAP (paper)": [11.9, 17.4, 23.2, 12.5, 10.5, 12.7],
        },
    },
    2: {
        "columns": ["ap", "ap50", "ap25"],
        "rows": {
            "Mask3D": [5.8, 8.5, 10.7],
            "OpenMask3D": [13.1, 18.4, 24.2],
            "OpenScene": [7.3, 9.4, 11.2],
            "OV-MAP (paper)": [14.2, 19.6, 28.1],
        },
    },
    3: {
        "columns": ["ap", "ap50", "ap25"],
        "rows": {
            "Raw depth (paper)": [11.1, 17.1, 22.5],
            "Synthetic depth (paper)": [10.1, 15.9, 20.7],
            "Supplemented depth (paper)": [11.9, 17.4, 23.2],
        },
    },
}

# Our rows of Tables I and III: experiment → the row's name. Table II keeps the paper's pipeline.
EXPERIMENTS = {
    "ovmap_paper": "OV-MAP, the paper's pipeline",
    "ovmap_reference": "OV-MAP, the released settings",
    "baseline_sam3d": "SAM3D as released",
    "baseline_maskclustering": "MaskClustering as released",
    "ovmap_plus": "ovmap_plus",
}
DEPTHS = ("raw", "synthetic", "supplemented")

# Table I with the simulated encoder (``--simulated``): row → overrides on experiment=ovmap_paper.
SIMULATED = {
    "best view, box of its 2D mask (the paper's crop)": [],
    "best view, mask box, outside the mask black": ["embed.crop=mask_box_masked"],
    "best view, box of the visible points": ["embed.crop=points"],
    "top-5 views, 3 crop levels (OpenMask3D's extractor, no SAM)": ["embed.views=topk"],
    "best view, mask box; ranked by the instance score": [
        "eval.uniform_scores=false",
        "eval.semantic_score=instance",
    ],
    "best view, mask box; ranked by the class similarity": [
        "eval.uniform_scores=false",
        "eval.semantic_score=similarity",
    ],
    "best view, mask box; ranked by score x similarity": [
        "eval.uniform_scores=false",
        "eval.semantic_score=product",
    ],
}
SCENE_KINDS = ("synthetic", "scannet_format")


def simulated_runs(scene_overrides: list[str]) -> dict[str, list[str]]:
    """Our rows of Table I with ``embed=simulated``: row name → Hydra overrides."""
    base = ["experiment=ovmap_paper", "embed=simulated", "eval=scannet200", *scene_overrides]
    return {f"{name} (simulated)": [*base, *extra] for name, extra in SIMULATED.items()}


def scannet_format_overrides(root: Path, seeds: list[int]) -> list[str]:
    """Writes the ScanNet-format scenes of ``seeds`` under ``root`` (once; the reconstructed
    mesh, view-consistent mask errors) and gives the overrides that read them all."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_pipeline import scannet_overrides, scene_folder, write_scannet_format_scene

    from ovmap.data.labels import LABEL_MAP_NAME

    names = []
    merged = root / "scannet"  # one dataset root for all: each scene linked into its scans/
    (merged / "scans").mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        fields = ((480, 640), 2, "reconstructed", "consistent", seed, None)
        folder = scene_folder(root / "scenes", *fields)
        info = write_scannet_format_scene(folder, *fields)
        names.append(info["scene"])
        link = merged / "scans" / info["scene"]
        if not link.is_symlink():
            link.symlink_to(folder / "scans" / info["scene"])
        labels = merged / LABEL_MAP_NAME
        if not labels.exists():
            shutil.copyfile(folder / LABEL_MAP_NAME, labels)
    overrides = scannet_overrides(root / "scannet", names[0])
    return [o for o in overrides if not o.startswith("dataset.scenes=")] + [
        f"dataset.scenes=[{','.join(names)}]"
    ]


def runs(table: int, experiments: list[str]) -> dict[str, list[str]]:
    """Our runs of ``table``: row name → Hydra overrides (before ``dataset.root`` and the
    user's overrides). Table III's depth modes replace each experiment's depth (for
    ``ovmap_reference`` its released rule, synthetic only where raw is 0, stays; the release's
    own synthetic-depth source is issue 27's item 2)."""
    scannet = ["dataset=scannet", "eval=scannet200", "embed=clip"]

    def of(e: str) -> list[str]:
        # SAM3D's maps record no best view (the paper's eq. 5 crop): their features come from
        # the released extractor's top-k views of each instance's points (our choice; the paper
        # does not say how it labelled SAM3D's masks).
        # MaskClustering's features are its own: each object's 5 masks of highest coverage, 3
        # crops each (embed.views=masks, its released extractor).
        views = {
            "baseline_sam3d": ["embed.views=topk"],
            "baseline_maskclustering": ["embed.views=masks"],
        }
        return [f"experiment={e}", *scannet, *views.get(e, [])]

    if table == 1:
        return {f"{EXPERIMENTS[e]} (this run)": of(e) for e in experiments}
    if table == 2:
        return {
            "ovmap (this run)": [
                "experiment=ovmap_paper",
                "dataset=replica",
                "eval=replica",
                "embed=clip",
            ]
        }
    return {
        f"{EXPERIMENTS[e]}: {mode} depth (this run)": [*of(e), f"depth={mode}"]
        for e in experiments
        for mode in DEPTHS
    }


HEADERS = {
    "ap": "AP",
    "ap50": "AP50",
    "ap25": "AP25",
    "head": "head (AP)",
    "common": "common (AP)",
    "tail": "tail (AP)",
}


def run_table(
    table: int,
    root: str | None,
    out: Path,
    extra: list[str],
    experiments: list[str] | None = None,
    ours: dict[str, list[str]] | None = None,
    runs_dir: Path | None = None,
) -> list[tuple[str, list[float | None]]]:
    """Runs our rows of ``table`` (Tables I and III: one per experiment of ``experiments``,
    default all of ``EXPERIMENTS``; or the rows ``ours`` gives, row name → overrides) and returns
    every row (paper's first, ours after) in percent. ``root`` None: the rows' overrides name
    their data. Each run's folder goes under ``runs_dir`` (default ``out``)."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs
    from ovmap.run import run

    register_configs()
    columns = PAPER[table]["columns"]
    rows: list[tuple[str, list[float | None]]] = [
        (k, list(v)) for k, v in PAPER[table]["rows"].items()
    ]
    if ours is None:
        ours = runs(table, experiments or list(EXPERIMENTS))
    for i, (name, overrides) in enumerate(ours.items()):
        data = [] if root is None else [f"dataset.root={root}"]
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", [*overrides, *data, *extra])
        folder = (runs_dir or out) / f"table{table}_run{i}"
        run(cfg, folder)
        metrics = json.loads((folder / "metrics.json").read_text())
        rows.append((name, [None if metrics.get(c) is None else 100 * metrics[c] for c in columns]))
    return rows


def markdown(table: int, rows: list[tuple[str, list[float | None]]]) -> str:
    columns = PAPER[table]["columns"]
    lines = [
        "| model | " + " | ".join(HEADERS[c] for c in columns) + " |",
        "| --- | " + " | ".join("---" for _ in columns) + " |",
    ]
    for name, values in rows:
        cells = ["–" if v is None else f"{v:.1f}" for v in values]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    parser = argparse.ArgumentParser(description="Reproduce a table of the OV-MAP paper.")
    parser.add_argument("table", type=int, choices=sorted(PAPER))
    parser.add_argument(
        "--root", help="dataset root (ScanNet for I and III, Replica for II); not with --simulated"
    )
    parser.add_argument(
        "--simulated",
        action="store_true",
        help="Table I with the simulated encoder (embed=simulated) on benchmark scenes, no CLIP",
    )
    parser.add_argument("--scenes", choices=SCENE_KINDS, default="synthetic")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--scene-root",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ovmap_paper_tables_scenes",
        help="where --scenes scannet_format writes its scenes (once)",
    )
    parser.add_argument(
        "--runs",
        type=Path,
        help="where each row's run folder goes (default: --out; --simulated: a temporary folder)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="default experiments/results/paper_tables (--simulated: paper_tables_simulated_<scenes>)",
    )
    parser.add_argument(
        "--experiments",
        nargs="+",
        choices=list(EXPERIMENTS),
        default=list(EXPERIMENTS),
        help="our rows of Tables I and III (default: all)",
    )
    args = parser.parse_args(argv)
    if args.out is None:
        tail = f"_simulated_{args.scenes}" if args.simulated else ""
        args.out = ROOT / "experiments" / "results" / f"paper_tables{tail}"
    ours = None
    if args.simulated:
        if args.table != 1 or args.root is not None:
            parser.error("--simulated makes Table I on benchmark scenes: give no --root")
        if args.scenes == "synthetic":
            seeds = ",".join(str(s) for s in args.seeds)
            scene_overrides = ["dataset=synthetic", f"dataset.seeds=[{seeds}]"]
        else:
            scene_overrides = scannet_format_overrides(args.scene_root, args.seeds)
        ours = simulated_runs(scene_overrides)
    elif args.root is None:
        parser.error("--root is required (or --simulated for Table I without CLIP weights)")
    runs_dir = args.runs
    if runs_dir is None and args.simulated:
        runs_dir = Path(tempfile.mkdtemp(prefix="ovmap_paper_tables_runs_"))
    rows = run_table(args.table, args.root, args.out, extra, args.experiments, ours, runs_dir)
    text = markdown(args.table, rows)
    if args.simulated:
        text += (
            f"\nRows marked (simulated): {args.scenes} scenes (seeds {args.seeds}), features from "
            "the simulated encoder (embed=simulated: made from the ground truth, not CLIP; "
            "ovmap.embed.simulated). They compare view policies and rankings with each other; "
            "the paper's rows (real ScanNet200, CLIP) are shown for the layout only.\n"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"table{args.table}.md").write_text(text)
    with open(args.out / f"table{args.table}.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["model", *PAPER[args.table]["columns"]])
        for name, values in rows:
            writer.writerow([name, *("" if v is None else f"{v:.2f}" for v in values)])
    print(text)
    print(
        f"wrote {args.out / f'table{args.table}.md'} and .csv; run folders under {runs_dir or args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
