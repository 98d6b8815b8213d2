"""The paper's tables, one command each: runs the experiment over a dataset root and prints the table
in the paper's layout (markdown) beside the paper's own numbers, and writes a CSV.

    # Table I: ScanNet200 (AP, AP50, AP25, head, common, tail)
    .venv/bin/python experiments/paper_tables.py 1 --root /data/scannet -- segmenter=precomputed \\
        segmenter.root=/data/cropformer embed.encoder.checkpoint=/weights/vit-h-14.bin
    # Table II: Replica (AP, AP50, AP25)
    .venv/bin/python experiments/paper_tables.py 2 --root /data/replica -- segmenter=precomputed
    # Table III: depth ablation on ScanNet200 (raw / synthetic / supplemented)
    .venv/bin/python experiments/paper_tables.py 3 --root /data/scannet -- segmenter=precomputed

Tables I and III get one row (Table III: three) for each of ``--experiments`` (default
``ovmap_paper ovmap_reference baseline_sam3d ovmap_plus``).

Everything after ``--`` is passed to the job as Hydra overrides (mask source, CLIP weights,
``dataset.scenes=[...]`` for a subset). Each run's folder (metrics.json, maps, pictures) lands under
``--out``; the table is printed and written as ``table<N>.md`` and ``table<N>.csv`` there.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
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
    "ovmap_plus": "ovmap_plus",
}
DEPTHS = ("raw", "synthetic", "supplemented")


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
        return [
            f"experiment={e}",
            *scannet,
            *(["embed.views=topk"] if e == "baseline_sam3d" else []),
        ]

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
    table: int, root: str, out: Path, extra: list[str], experiments: list[str] | None = None
) -> list[tuple[str, list[float | None]]]:
    """Runs our rows of ``table`` (Tables I and III: one per experiment of ``experiments``,
    default all of ``EXPERIMENTS``) and returns every row (paper's first, ours after) in
    percent."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs
    from ovmap.run import run

    register_configs()
    columns = PAPER[table]["columns"]
    rows: list[tuple[str, list[float | None]]] = [
        (k, list(v)) for k, v in PAPER[table]["rows"].items()
    ]
    for i, (name, overrides) in enumerate(runs(table, experiments or list(EXPERIMENTS)).items()):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", [*overrides, f"dataset.root={root}", *extra])
        folder = out / f"table{table}_run{i}"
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
        "--root", required=True, help="dataset root (ScanNet for I and III, Replica for II)"
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "experiments" / "results" / "paper_tables"
    )
    parser.add_argument(
        "--experiments",
        nargs="+",
        choices=list(EXPERIMENTS),
        default=list(EXPERIMENTS),
        help="our rows of Tables I and III (default: all)",
    )
    args = parser.parse_args(argv)
    rows = run_table(args.table, args.root, args.out, extra, args.experiments)
    text = markdown(args.table, rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"table{args.table}.md").write_text(text)
    with open(args.out / f"table{args.table}.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["model", *PAPER[args.table]["columns"]])
        for name, values in rows:
            writer.writerow([name, *("" if v is None else f"{v:.2f}" for v in values)])
    print(text)
    print(f"wrote {args.out / f'table{args.table}.md'} and .csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
