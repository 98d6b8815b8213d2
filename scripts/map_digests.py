"""Digests of the instance maps every pipeline variant makes on the synthetic presets.

Run it on two commits and compare, to show that a refactor changed no map (issue 12)::

    python scripts/map_digests.py --out before.json          # on the old commit
    python scripts/map_digests.py --out after.json           # on the new one
    python scripts/map_digests.py --compare before.json after.json

Maps are built in memory through the Hydra configs only (``instantiate`` of the dataset, the
segmenter and the pipeline), so the script runs on any commit whatever its module layout. A
digest is the SHA-1 of each of the map's arrays (point_instance, scores, best_view, best_label).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.testing import PIPELINE_VARIANTS  # noqa: E402

RUNS: list[tuple[str, list[str]]] = [
    *[("tiny", v) for v in PIPELINE_VARIANTS if "superpoints=precomputed" not in v],
    ("default", []),
    ("default", ["lift=unproject"]),
    ("tiny", ["experiment=ovmap_plus_consensus"]),
    ("tiny", ["experiment=baseline_maskclustering"]),
]
"""(preset, overrides on top of ``experiment=ovmap_paper``) of every map digested: every device
variant but ``superpoints=precomputed`` (synthetic scenes carry no segs.json), MaskClustering's
view-consensus merge inside OV-MAP and MaskClustering as released."""

ARRAYS = ("point_instance", "scores", "best_view", "best_label")


def _digest(t) -> str:
    return hashlib.sha1(t.detach().cpu().contiguous().numpy().tobytes()).hexdigest()


def digests() -> dict[str, dict]:
    register_configs()
    out = {}
    scenes = {}
    for preset, overrides in RUNS:
        name = f"{preset}: " + (" ".join(overrides) or "ovmap_paper")
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose(
                "config", ["experiment=ovmap_paper", f"dataset.preset={preset}", *overrides]
            )
        if preset not in scenes:
            dataset = instantiate(cfg.dataset)
            scenes[preset] = dataset.load_scene(dataset.scene_names()[0])
        t0 = time.perf_counter()
        imap = instantiate(cfg.pipeline).run(scenes[preset], instantiate(cfg.segmenter))
        out[name] = {a: _digest(getattr(imap, a)) for a in ARRAYS}
        out[name]["instances"] = imap.num_instances
        print(
            f"{name}: {imap.num_instances} instances, {time.perf_counter() - t0:.1f} s", flush=True
        )
    return out


def compare(a: Path, b: Path) -> int:
    old, new = json.loads(a.read_text()), json.loads(b.read_text())
    rows = sorted(old.keys() | new.keys())
    same = 0
    print(f"| map | {a.name} vs {b.name} |\n| --- | --- |")
    for name in rows:
        if name not in old or name not in new:
            verdict = "missing in " + (a.name if name not in old else b.name)
        elif old[name] == new[name]:
            verdict, same = "identical", same + 1
        else:
            diff = [k for k in old[name] if old[name][k] != new[name].get(k)]
            verdict = "DIFFERENT: " + ", ".join(diff)
        print(f"| {name} | {verdict} |")
    print(f"\n{same} of {len(rows)} maps identical")
    return 0 if same == len(rows) else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the digests here (JSON)")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    args = parser.parse_args()
    if args.compare:
        return compare(*args.compare)
    result = digests()
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
