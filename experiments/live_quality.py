"""Live maps against the offline map of the same frames (issue 14, item 7): class-agnostic AP of
the offline OV-MAP map, the live map over the scene's mesh (prior: it must be the offline map
exactly) and the live map without a prior (the cloud grown from the frames) with either
superpoint choice that works on a grown cloud.

A live map without a prior lives on its own cloud; it is carried to the ground-truth mesh by
nearest neighbour (``ovmap.live.mapper.carry_to``) and scored twice: over **all** the mesh's points (the
issue's protocol) and over the points some frame's raw depth **saw** (``observed_points``): a
generated scene's mesh also has surfaces no frame saw (under and behind objects, in the sensor's
holes), which the offline map reaches through the mesh's superpoints and a grown cloud cannot
hold. Every map is scored on the same points in each column. The last row of each scene is the
protocol's ceiling: every grown point takes the ground-truth instance of its nearest mesh point
and that labelling is carried back, so no live map on that cloud can score higher.

Scenes: generated presets (in memory; their frames, masks and GT are fixed by the seed) and, with
``--scannet-format``, the ScanNet-format scene of ``benchmarks/bench_pipeline.py`` read back
through ``dataset=scannet segmenter=precomputed``. Masks are made once per scene and given to
every map. Prints a markdown table and writes JSON + markdown to ``experiments/results/``.

    .venv/bin/python experiments/live_quality.py --presets default scannet --scannet-format

``--diagnose`` instead swaps one thing at a time between the offline map on the mesh and the live
map on the grown cloud, to tell where the no-prior map loses (superpoints, the grown cloud,
growth order, the carry), with **oracle superpoints** (each ground-truth instance one superpoint,
unannotated points keeping their Felzenszwalb segments) as the yardstick on both clouds; "seen"
is scored at two depth tolerances (a 5 cm tolerance also counts the table under a book as seen).
It writes ``live_quality_diagnosis.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from eval import evaluate  # noqa: E402
from ovmap.config import CONF_DIR, register_configs  # noqa: E402
from ovmap.data.types import Scene  # noqa: E402
from ovmap.job import eval_scene_of  # noqa: E402
from ovmap.live.cli import live_mapper  # noqa: E402
from ovmap.live.mapper import LiveMapper, carry_to, gt_on, observed_points  # noqa: E402
from ovmap.map import InstanceMap  # noqa: E402
from ovmap.ops.superpoints import segment_mesh  # noqa: E402
from ovmap.stages.superpoints import Superpoints  # noqa: E402
from ovmap.synthetic import make_synthetic_scene  # noqa: E402
from ovmap.utils.io import write_results  # noqa: E402

ROWS = {
    "offline (mesh)": None,
    "live, prior (mesh)": ["live.prior=true"],
    "live, no prior, grown mesh (live_no_prior)": ["experiment=live_no_prior"],
    "live, no prior, cloud, felzenszwalb_cloud": ["experiment=live_no_prior_cloud"],
    "live, no prior, cloud, no superpoints": ["experiment=live_no_prior_cloud", "superpoints=none"],
}

ONLY: list[str] = []
"""The ``ROWS`` to run (``--rows``; none = all); the offline row always runs."""

BASE: list[str] = []
"""Overrides every map starts from (``--base``; none = the framework's default pipeline)."""


def _cfg(overrides: list[str]):
    return compose("live", [*BASE, *overrides])


def _ap(imap: InstanceMap, gt: torch.Tensor, keep: torch.Tensor | None = None) -> dict:
    if keep is not None:
        imap = InstanceMap(
            imap.scene_name,
            imap.points[keep],
            imap.colors[keep],
            imap.point_instance[keep],
            imap.scores,
        )
        gt = gt[keep]
    s = evaluate([eval_scene_of(imap, gt, True)], "class_agnostic").summary()
    return {k: round(100 * s[k], 1) for k in ("ap", "ap50", "ap25")}


def _scenes(args):
    """(name, scene, segmenter) of every scene, made one at a time as the caller asks."""
    for seed in args.seeds:
        for preset in args.presets:
            scene = make_synthetic_scene(preset, seed=seed, mesh=args.mesh, **args.set)
            with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
                segmenter = instantiate(_cfg([f"segmenter.errors={args.errors}"]).segmenter)
            yield f"synthetic {preset} s{seed}", scene, segmenter
        if args.scannet_format:
            from bench_pipeline import read_scannet_format_scene

            scene, segmenter, info = read_scannet_format_scene(
                args.scene_root, 2, args.mesh, args.errors, seed, args.set
            )
            yield f"ScanNet-format {info['scene']}", scene, segmenter


def _mapper(cfg, scene) -> LiveMapper:
    """The live mapper ``cfg`` makes for ``scene`` (its prior, or a cloud and mesh grown)."""
    return live_mapper(cfg, scene if cfg.live.prior else None)


def _rows(name: str, scene, segmenter) -> list[dict]:
    segmenter.prepare(scene)
    masks = [segmenter(scene.frames[i]) for i in range(len(scene.frames))]
    seen = observed_points(scene)
    gt = scene.gt.instance_ids
    rows, offline, grown = [], None, None
    for label, overrides in ROWS.items():
        if ONLY and label.split(" (")[0] not in ONLY and label not in ONLY:
            continue
        cfg = _cfg(overrides or [])
        start = time.perf_counter()
        if overrides is None:
            imap = instantiate(cfg.pipeline).run(scene, segmenter)
        else:
            live = _mapper(cfg, scene)
            prior = bool(cfg.live.prior)
            for i in range(len(scene.frames)):
                live.add(scene.frames[i], masks[i])
            imap = live.snapshot()
            if not prior:
                grown = live.cloud
                imap = carry_to(imap, scene, max_distance=float("inf"))
        seconds = time.perf_counter() - start
        row = {
            "scene": name,
            "map": label,
            "instances": imap.num_instances,
            "all": _ap(imap, gt),
            "observed": _ap(imap, gt, seen),
            "observed_fraction": round(float(seen.float().mean()), 3),
            "seconds": round(seconds, 2),
        }
        if overrides is None:
            offline = imap
        elif label.startswith("live, prior"):
            row["equals_offline"] = bool(
                torch.equal(imap.point_instance, offline.point_instance)
                and torch.equal(imap.best_view, offline.best_view)
            )
        rows.append(row)
        print(f"{name}: {label}: {row['all']} {row['observed']}", file=sys.stderr, flush=True)
    if grown is None:
        return rows
    # the protocol's ceiling: every grown point takes the GT instance of its nearest mesh point,
    # and that labelling is carried back; no live map on this cloud can score higher
    ids, inst = torch.unique(gt_on(grown.points, scene), return_inverse=True)
    oracle = InstanceMap(name, grown.points, grown.colors, inst, torch.ones(ids.numel()))
    oracle = carry_to(oracle, scene, max_distance=float("inf"))
    rows.append(
        {
            "scene": name,
            "map": "ceiling: GT through the grown cloud",
            "instances": int(ids.numel()),
            "all": _ap(oracle, gt),
            "observed": _ap(oracle, gt, seen),
            "observed_fraction": round(float(seen.float().mean()), 3),
            "seconds": 0.0,
        }
    )
    return rows


NO_PRIOR = ["experiment=live_no_prior_cloud"]
CLOUD_SP = ["superpoints=felzenszwalb_cloud", "superpoints.knn=8", "superpoints.color_weight=0.5"]


class _OracleSuperpoints:
    """A superpoint stage that hands out the oracle segments of any cloud: each point takes the
    ground-truth instance of its nearest mesh point; unannotated points (GT 0) keep the segments
    of the stage it wraps."""

    def __init__(self, stage, scene: Scene):
        self.stage, self.method, self.scene = stage, stage.method, scene

    def run(self, scene: Scene, view_dirs=None) -> Superpoints:
        own = self.stage.run(scene, view_dirs).superpoint.cpu()
        gt = gt_on(scene.points, self.scene)
        key = torch.where(gt > 0, (gt + 1) * (own.max() + 1), own)
        return Superpoints.of(torch.unique(key, return_inverse=True)[1].to(scene.points.device))


def _live(scene, masks, overrides: list[str], oracle: bool = False) -> LiveMapper:
    live = _mapper(_cfg(overrides), scene)
    if oracle:
        live.pipeline.superpoints = _OracleSuperpoints(live.pipeline.superpoints, scene)
    for i in range(len(scene.frames)):
        live.add(scene.frames[i], masks[i])
    live.snapshot()
    return live


def _diagnosis_rows(name: str, scene, segmenter) -> list[dict]:
    segmenter.prepare(scene)
    masks = [segmenter(scene.frames[i]) for i in range(len(scene.frames))]
    gt = scene.gt.instance_ids
    seen = {tol: observed_points(scene, tol) for tol in (0.05, 0.02)}
    felz = segment_mesh(scene.points, scene.faces, 0.05, 20, relabel=True)
    key = torch.where(gt > 0, (gt + 1) * (felz.max() + 1), felz)
    mesh_oracle = Scene(
        scene.name, scene.points, scene.colors, scene.faces, scene.frames, gt=scene.gt,
        superpoints=torch.unique(key, return_inverse=True)[1], meta=scene.meta,
    )  # fmt: skip

    def offline(on, overrides):
        return instantiate(_cfg(overrides).pipeline).run(on, segmenter)

    maps = {
        "mesh: offline, felzenszwalb (the paper)": lambda: offline(scene, []),
        "mesh: offline, superpoints=none": lambda: offline(scene, ["superpoints=none"]),
        "mesh: offline, felzenszwalb_cloud on its vertices": lambda: offline(scene, CLOUD_SP),
        "mesh: offline, oracle superpoints": lambda: offline(
            mesh_oracle, ["superpoints=precomputed"]
        ),
    }
    rows, lives = [], {}
    lives["live"] = _live(scene, masks, NO_PRIOR)
    grown = lives["live"].cloud
    grown_scene = Scene(
        scene.name, grown.points.cpu(), grown.colors.cpu(), None, scene.frames, meta=scene.meta
    )
    ids, inst = torch.unique(gt_on(grown.points, scene), return_inverse=True)
    maps |= {
        "grown: offline on the final grown cloud, felzenszwalb_cloud": lambda: offline(
            grown_scene, NO_PRIOR
        ),
        "grown: live, felzenszwalb_cloud (live_no_prior)": lambda: lives["live"].latest,
        "grown: live, oracle superpoints": lambda: _live(scene, masks, NO_PRIOR, True).latest,
        "grown: ceiling, GT through the grown cloud": lambda: InstanceMap(
            name, grown.points, grown.colors, inst, torch.ones(ids.numel())
        ),
    }
    for label, make in maps.items():
        imap = make()
        if label.startswith("grown"):
            imap = carry_to(imap, scene, max_distance=float("inf"))
        row = {"scene": name, "map": label, "instances": imap.num_instances, "all": _ap(imap, gt)}
        row |= {f"seen {int(t * 100)} cm": _ap(imap, gt, s) for t, s in seen.items()}
        rows.append(row)
        print(f"{name}: {label}: {row}", file=sys.stderr, flush=True)
    return rows


def _diagnosis_markdown(rows: list[dict]) -> str:
    cols = [k for k in rows[0] if k.startswith("seen")]
    head = "| scene | map | K | AP | " + " | ".join(f"AP ({c})" for c in cols) + " |\n"
    head += "| --- " * (4 + len(cols)) + "|\n"
    return (
        head
        + "\n".join(
            f"| {r['scene']} | {r['map']} | {r['instances']} | {r['all']['ap']} | "
            + " | ".join(str(r[c]["ap"]) for c in cols)
            + " |"
            for r in rows
        )
        + "\n"
    )


def _markdown(rows: list[dict]) -> str:
    head = (
        "| scene | map | K | AP | AP50 | AP25 | AP (seen) | AP50 (seen) | AP25 (seen) | s |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
    )
    lines = []
    for r in rows:
        a, o = r["all"], r["observed"]
        extra = " (= offline)" if r.get("equals_offline") else ""
        lines.append(
            f"| {r['scene']} ({r['observed_fraction']:.0%} seen) | {r['map']}{extra} | "
            f"{r['instances']} | {a['ap']} | {a['ap50']} | {a['ap25']} | {o['ap']} | "
            f"{o['ap50']} | {o['ap25']} | {r['seconds']} |"
        )
    return head + "\n".join(lines) + "\n"


def _field(kv: str) -> tuple[str, object]:
    """``FIELD=VALUE`` of ``--set`` as (field, int | float | str)."""
    key, sep, value = kv.partition("=")
    if not sep:
        raise SystemExit(f"--set takes FIELD=VALUE; got {kv!r}")
    for kind in (int, float):
        try:
            return key, kind(value)
        except ValueError:
            pass
    return key, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="*", default=["default", "scannet"])
    parser.add_argument("--seeds", type=int, nargs="*", default=[0], help="scene seeds")
    parser.add_argument(
        "--base", nargs="*", default=[], help="overrides under every map (none = the default)"
    )
    parser.add_argument("--scannet-format", action="store_true")
    tmp = Path(tempfile.gettempdir())
    parser.add_argument("--scene-root", type=Path, default=tmp / "ovmap_bench_scannet_format")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--diagnose", action="store_true", help="swap one thing at a time")
    parser.add_argument(
        "--mesh", default="exact", choices=("reconstructed", "exact"), help="every scene's"
    )
    parser.add_argument(
        "--errors", default="iid", choices=("consistent", "iid"), help="every scene's masks"
    )
    parser.add_argument("--stem", default=None, help="results file name (default live_quality)")
    parser.add_argument(
        "--rows", nargs="*", default=[], help="the ROWS to run (labels; none = all)"
    )
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="preset fields of the generated and ScanNet-format scenes, e.g. fuse_drift=0",
    )
    args = parser.parse_args()
    args.set = dict(_field(kv) for kv in args.set)
    BASE[:] = args.base
    ONLY[:] = ["offline (mesh)", *args.rows] if args.rows else []
    register_configs()
    rows = []
    for name, scene, segmenter in _scenes(args):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            rows.extend((_diagnosis_rows if args.diagnose else _rows)(name, scene, segmenter))
        _write(args, rows)  # after every scene: a long run keeps what it measured


def _write(args, rows: list[dict]) -> None:
    if args.diagnose:
        write_results(
            args.out,
            "live_quality_diagnosis",
            rows,
            _diagnosis_markdown(rows),
            "Class-agnostic AP (%) where the no-prior live map loses (issue 14, item 7): "
            "`experiments/live_quality.py --diagnose`; grown-cloud maps carried to the GT mesh by "
            "nearest neighbour; 'seen N cm' = over the GT points some frame's raw depth saw "
            "within N cm.",
        )
    else:
        write_results(
            args.out,
            args.stem or "live_quality",
            rows,
            _markdown(rows),
            "Class-agnostic AP (%) of live maps against the offline map of the same frames and "
            "masks; no-prior maps carried to the GT mesh by nearest neighbour; '(seen)' = over "
            "the GT points some frame's raw depth saw.",
        )


if __name__ == "__main__":
    main()
