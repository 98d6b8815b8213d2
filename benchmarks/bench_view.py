"""ovmap-view: how long the viewer takes to serve a run, recolour the cloud, show an instance's
best view and answer a query, on the demo's scene (the `default` synthetic preset, 174k points).

The run folder is made here first (``experiment=ovmap_paper``, the map saved with its config, as
``ovmap`` writes it); the viewer is then timed in a fresh process, so nothing is cached: the start
includes loading the map and regenerating the synthetic scene for its ground truth, the first
best view renders its frame. Wall-clock on this machine; the page's actions first and median of
``--repeat``. No
browser is involved (the page's server-side work only). Prints a table and writes JSON.

    .venv/bin/python benchmarks/bench_view.py [--preset default] [--out benchmarks/results/bench_view.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


class _HashEncoder:
    """A weightless text encoder (a fixed random vector per text): queries without CLIP weights."""

    def encode_text(self, texts):
        out = []
        for text in texts:
            g = torch.Generator().manual_seed(abs(hash(text)) % (2**31))
            out.append(torch.nn.functional.normalize(torch.randn(16, generator=g), dim=0))
        return torch.stack(out)


def measure(run: Path, repeat: int) -> dict:
    """Times the viewer on a run folder, in this (fresh) process: nothing is cached yet."""
    from ovmap.view.app import Viewer
    from ovmap.view.source import ViewSource

    t0 = time.perf_counter()
    viewer = Viewer(ViewSource(run, encoder=_HashEncoder()), port=0)
    start = time.perf_counter() - t0
    try:

        def timed(action) -> list[float]:
            times = []
            for _ in range(repeat):
                t = time.perf_counter()
                action()
                times.append(time.perf_counter() - t)
            return times

        modes = iter(["instance", "errors"] * repeat)
        recolour = timed(lambda: setattr(viewer.mode, "value", next(modes)))
        picks = iter([0, 1] * repeat)  # each call shows another instance
        select = timed(lambda: viewer.select(next(picks)))
        query = timed(lambda: viewer.run_query("a chair"))
    finally:
        viewer.close()
    imap = viewer.view.imap
    return {
        "scene": imap.scene_name,
        "points": int(imap.points.shape[0]),
        "instances": imap.num_instances,
        "start_s": round(start, 2),
        "recolour_first_s": round(recolour[0], 3),
        "recolour_median_s": round(statistics.median(recolour), 3),
        "best_view_first_s": round(select[0], 3),
        "best_view_median_s": round(statistics.median(select), 3),
        "query_median_s": round(statistics.median(query), 3),
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/bench_view.json")
    parser.add_argument("--measure", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure is not None:  # the child: a cold process on a run folder
        print(json.dumps(measure(args.measure, args.repeat)))
        return
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from ovmap.config import CONF_DIR, register_configs
    from ovmap.synthetic import make_synthetic_scene

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["experiment=ovmap_paper", f"dataset.preset={args.preset}"])
    scene = make_synthetic_scene(args.preset, seed=0)
    imap = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    imap.features = torch.nn.functional.normalize(torch.randn(imap.num_instances, 16), dim=1)
    imap.config = OmegaConf.to_container(cfg, resolve=True)
    with tempfile.TemporaryDirectory() as tmp:
        imap.save(Path(tmp) / "maps" / f"{scene.name}.npz")
        cmd = [sys.executable, __file__, "--measure", tmp, "--repeat", str(args.repeat)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    rows = json.loads(out.strip().splitlines()[-1])
    print(
        "| scene | points | instances | start s | recolour s (first, median) | best view s (first, median) | query s |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print(
        f"| {rows['scene']} | {rows['points']} | {rows['instances']} | {rows['start_s']} | "
        f"{rows['recolour_first_s']}, {rows['recolour_median_s']} | "
        f"{rows['best_view_first_s']}, {rows['best_view_median_s']} | {rows['query_median_s']} |"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
