"""The `ovmap-live` entry point: one scene's frames streamed through ``LiveMapper``.

Per frame it reads the frame, segments it, adds it (the 3D part, timed alone) and logs it to the
viewer (``viz=``); every ``live.snapshot_every`` frames it takes a snapshot, writes it atomically
to ``<run>/live/latest.npz`` with ``<run>/live/status.json`` (so a viewer or a script can follow
the run) and answers ``live.queries``. At the end it writes the final map
(``<run>/maps/<scene>.npz``), scores it when the scene has ground truth and writes
``<run>/metrics.json``: the AP table, the per-frame latency (p50 / p95), the snapshot times,
the peak memory, the thread counts it ran with (``threads``, ``ovmap.utils.threads``: ``auto``
is one thread) and the seconds the scoring took (``score_s``, after the stream: never part of
the latency figures).

Without a prior (``live.prior=false``) the final map lives on the grown cloud; it is scored
carried to the ground-truth mesh by nearest neighbour (``ovmap.live.mapper.carry_to``), over
all the mesh's points and over the points some frame's depth saw
(``ovmap.live.mapper.observed_points``).
"""

from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path

import hydra
import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from eval import evaluate, get_benchmark
from ovmap.config import CONF_DIR, check_composed, check_fields_of, register_configs
from ovmap.data.types import Scene, SceneStream
from ovmap.embed.stage import EmbedStage
from ovmap.errors import InputError
from ovmap.job import build, eval_scene_of
from ovmap.live.folder import LiveFolder
from ovmap.live.mapper import LiveMapper, carry_to, observed_points
from ovmap.live.rerun_log import LiveLogger, build_logger
from ovmap.live.settings import LiveSettings
from ovmap.map import InstanceMap
from ovmap.segment2d.base import Segmenter
from ovmap.utils.cli import guarded_main, report_hydra_errors
from ovmap.utils.params import constraints_of
from ovmap.utils.progress import progress
from ovmap.utils.threads import thread_policy

log = logging.getLogger("ovmap.live")

__all__ = ["latency_summary", "main", "run_live"]


def latency_summary(seconds: list[float]) -> dict[str, float]:
    """p50 / p95 / max / mean of per-frame times, in milliseconds (NaN for none).

    Example:
        >>> latency_summary([0.01, 0.02, 0.03])["p50_ms"]
        20.0
    """
    if not seconds:
        return {k: float("nan") for k in ("p50_ms", "p95_ms", "max_ms", "mean_ms")}
    ms = np.asarray(seconds) * 1e3
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p95_ms": round(float(np.percentile(ms, 95)), 2),
        "max_ms": round(float(ms.max()), 2),
        "mean_ms": round(float(ms.mean()), 2),
    }


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _viz_node(cfg: DictConfig, out: Path) -> DictConfig:
    """The ``viz`` node with a relative ``path`` put inside the run folder."""
    node = OmegaConf.create(OmegaConf.to_container(cfg.viz, resolve=True))
    path = node.get("path")
    if path and not Path(path).is_absolute():
        node.path = str(out / path)
    return node


def _answers(mapper: LiveMapper, queries: list[str], top_k: int) -> dict[str, list[dict]]:
    if not queries:
        return {}
    hits = mapper.query(list(queries), top_k=top_k)
    return {
        q: [
            {
                "instance": h.instance,
                "similarity": round(float(h.similarity), 4),
                "centre": [round(float(x), 3) for x in h.centroid.tolist()],
                "bbox_min": [round(float(x), 3) for x in h.bbox_min.tolist()],
                "bbox_max": [round(float(x), 3) for x in h.bbox_max.tolist()],
            }
            for h in qh
        ]
        for q, qh in zip(queries, hits)
    }


def _score(cfg: DictConfig, mapper: LiveMapper, imap: InstanceMap, scene) -> dict:
    """AP of the final map against the scene's ground truth (empty without one)."""
    if scene is None or scene.gt is None:
        return {}
    benchmark = get_benchmark(cfg.eval.benchmark, base=cfg.eval.base)
    uniform = bool(cfg.eval.uniform_scores)
    if mapper.cloud is None:  # on the prior's own points
        result = evaluate([eval_scene_of(imap, scene.gt.instance_ids, uniform)], benchmark)
        return {"all": result.summary(), "table": result.table()}
    carried = carry_to(imap, scene, max_distance=float("inf"))
    result = evaluate([eval_scene_of(carried, scene.gt.instance_ids, uniform)], benchmark)
    seen = observed_points(scene, depth_tolerance=float(cfg.live.carry_distance))
    sub = InstanceMap(
        scene.name,
        carried.points[seen],
        carried.colors[seen],
        carried.point_instance[seen],
        carried.scores,
    )
    observed = evaluate([eval_scene_of(sub, scene.gt.instance_ids[seen], uniform)], benchmark)
    return {
        "all": result.summary(),
        "observed": observed.summary(),
        "observed_fraction": round(float(seen.float().mean()), 4),
        "table": result.table(),
    }


def live_mapper(
    cfg,
    scene: Scene | None = None,
    segmenter: Segmenter | None = None,
    embed: EmbedStage | None = None,
    name: str = "live",
) -> LiveMapper:
    """The ``LiveMapper`` of a composed ``ovmap-live`` config (``conf/live.yaml``): its pipeline
    and, without a prior (``live.prior=false``), the cloud and the mesh grown from the frames
    (``live.cloud``, ``live.mesh``, ``live.mesh_carry``). Build the config with the job's own
    compose; never from a file read back.

    Args:
        cfg: the composed config.
        scene: the prior (read only with ``live.prior=true``; then required).
        segmenter, embed, name: as ``LiveMapper``'s.
    """
    pipeline = build(cfg.pipeline, "pipeline")
    lc = cfg.live
    if lc.prior:
        if scene is None:
            raise InputError("live.prior=true needs the prior scene (its cloud or mesh)")
        return LiveMapper(pipeline, scene, segmenter, embed)
    return LiveMapper(
        pipeline,
        None,
        segmenter,
        embed,
        build(lc.cloud, "live.cloud"),
        name=name,
        mesh=None if lc.get("mesh") is None else build(lc.mesh, "live.mesh"),
        mesh_carry=lc.get("mesh_carry"),
    )


@dataclass
class LiveRun:
    """What ``open_live`` builds from the config before the stream starts."""

    name: str
    source: Scene | SceneStream
    scene: Scene | None  # the scene with a cloud (and maybe GT), for the prior and the scoring
    segmenter: Segmenter
    mapper: LiveMapper
    folder: LiveFolder
    logger: LiveLogger
    num_frames: int
    snapshot_every: int
    queries: list[str]
    top_k: int


@dataclass
class LiveTimes:
    """Seconds measured during the stream."""

    add: list[float] = field(default_factory=list)  # the 3D part of each frame (masks given)
    frame: list[float] = field(default_factory=list)  # read + segment + add
    snapshot: list[float] = field(default_factory=list)
    final_snapshot: float = float("nan")


def open_live(cfg: DictConfig, out: Path) -> LiveRun:
    """Builds the stream's parts: the dataset's scene (or its frames alone without a prior),
    the segmenter, the embed stage, the mapper, the run folder and the viewer's logger.

    Raises:
        InputError: bad ``live.*`` settings, an unknown scene, queries without CLIP features.
    """
    check_composed(cfg)
    check_fields_of(cfg.live, constraints_of(LiveSettings), "live")
    lc = cfg.live
    every = int(lc.snapshot_every)
    dataset = build(cfg.dataset, "dataset")
    names = dataset.scene_names()
    name = lc.scene if lc.scene is not None else (names[0] if names else None)
    if name is None or name not in names:
        raise InputError(f"live.scene={lc.scene!r} is not a scene of the dataset: {names[:10]}")
    # no prior: a bag or folder without a mesh gives its frames alone (nothing fused first)
    source = dataset.load_scene(name) if lc.prior else dataset.stream(name)
    scene = source if isinstance(source, Scene) else None  # with a cloud and maybe GT
    segmenter = build(cfg.segmenter, "segmenter")
    segmenter.prepare(source)
    embed = build(cfg.embed, "embed") if cfg.embed and "_target_" in cfg.embed else None
    if lc.queries and embed is None:
        raise InputError("live.queries need CLIP features: add embed=clip")
    mapper = live_mapper(cfg, scene, None, embed, name=name)
    folder = LiveFolder(out, name)
    logger = build_logger(_viz_node(cfg, out))
    n = len(source.frames)
    if lc.max_frames is not None:
        n = min(n, int(lc.max_frames))
    return LiveRun(
        name,
        source,
        scene,
        segmenter,
        mapper,
        folder,
        logger,
        n,
        every,
        list(lc.queries),
        int(lc.top_k),
    )


def stream_frames(run: LiveRun) -> tuple[LiveTimes, dict]:
    """Adds every frame, timing each; a snapshot every ``snapshot_every`` frames (written to the
    run folder, logged, its queries answered). Returns the times and the last answers."""
    times, answers = LiveTimes(), {}
    mapper, n = run.mapper, run.num_frames
    bar = progress(range(n), total=n, desc=f"{run.name} live", unit="frame")
    for i in bar:
        start = time.perf_counter()
        frame = run.source.frames[i]
        masks = run.segmenter(frame)
        t0 = time.perf_counter()
        mapper.add(frame, masks)
        now = time.perf_counter()
        times.add.append(now - t0)
        times.frame.append(now - start)
        run.logger.log_frame(frame, masks, i)
        if hasattr(bar, "set_postfix_str"):
            pts = mapper.points.shape[0]
            bar.set_postfix_str(f"add {times.add[-1] * 1e3:.0f} ms, {pts} pts")
        every = run.snapshot_every
        if every and (i + 1) % every == 0 and i + 1 < n and mapper.num_frames > len(mapper.skipped):
            t0 = time.perf_counter()
            snap = mapper.snapshot()
            times.snapshot.append(time.perf_counter() - t0)
            run.folder.write_snapshot(snap)
            answers = _answers(mapper, run.queries, run.top_k)
            run.logger.log_map(snap, None, i)
            run.folder.write_status(i + 1, n, snap, answers)
            log.info(
                "%s: frame %d/%d, %d instances, snapshot %.2f s",
                run.name,
                i + 1,
                n,
                snap.num_instances,
                times.snapshot[-1],
            )
    return times, answers


def finish_stream(cfg: DictConfig, run: LiveRun, times: LiveTimes) -> tuple[InstanceMap, dict]:
    """The final snapshot (timed, with the config it was made with), written as the scene's map
    and the latest snapshot, its queries answered and logged."""
    t0 = time.perf_counter()
    final = run.mapper.snapshot()
    times.final_snapshot = time.perf_counter() - t0
    final.config = OmegaConf.to_container(cfg, resolve=True)
    run.folder.write_final(final)
    answers = _answers(run.mapper, run.queries, run.top_k)
    run.logger.log_map(final, None, max(run.num_frames - 1, 0))
    return final, answers


def live_metrics(
    run: LiveRun, final: InstanceMap, times: LiveTimes, threads: dict, scores: dict, extra: dict
) -> dict:
    """``metrics.json``: the map's counts, the latencies, the memory, the threads and the AP."""
    return {
        "scene": run.name,
        "prior": run.mapper.cloud is None,
        "frames": run.num_frames,
        "skipped": len(run.mapper.skipped),
        "instances": final.num_instances,
        "points": int(final.points.shape[0]),
        "add": latency_summary(times.add),
        "frame": latency_summary(times.frame),
        "snapshot_s": [round(s, 3) for s in times.snapshot],
        "final_snapshot_s": round(times.final_snapshot, 3),
        "embedded": run.mapper.embedded,
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "threads": threads,
        **extra,
        **{k: v for k, v in scores.items() if k != "table"},
    }


def print_summary(metrics: dict, scores: dict, out: Path) -> None:
    """The run's lines: counts and latencies, the AP table (all GT points, then those the depth
    saw), each query's best answer, the run folder."""
    a, f = metrics["add"], metrics["frame"]
    print(
        f"{metrics['scene']}: {metrics['frames']} frames, {metrics['instances']} instances, "
        f"{metrics['points']} points; add p50 {a['p50_ms']} ms, p95 {a['p95_ms']} ms (with "
        f"reading and masks: p95 {f['p95_ms']} ms); final snapshot "
        f"{metrics['final_snapshot_s']:.2f} s; peak RSS {metrics['peak_rss_mb']} MB; "
        f"{metrics['threads']['compute']} compute thread(s)"
    )
    if "table" in scores:
        print(f"scored in {metrics['score_s']:.2f} s, after the stream")
        print(scores["table"])
        if "observed" in scores:
            o = scores["observed"]
            print(
                f"on the {scores['observed_fraction']:.0%} of GT points the depth saw: "
                f"AP {o['ap']:.3f}  AP50 {o['ap50']:.3f}  AP25 {o['ap25']:.3f}"
            )
    for q, hits in metrics["answers"].items():
        best = hits[0] if hits else None
        where = "nothing" if best is None else f"instance {best['instance']} at {best['centre']}"
        print(f"{q!r}: {where}")
    print(f"run folder: {out}")


def run_live(cfg: DictConfig, out_dir: str | Path | None = None) -> dict:
    """Streams ``cfg.live.scene`` (or the dataset's first scene) and returns the metrics:
    ``open_live`` → ``stream_frames`` → ``finish_stream`` → the scoring (after the stream, never
    part of its latency) → ``metrics.json`` and the final ``status.json``.

    Args:
        cfg: the composed ``conf/live.yaml`` and overrides.
        out_dir: the run folder; None = Hydra's run folder of the current job.
    """
    threads = thread_policy(cfg.get("threads", "auto"), "live")
    torch.manual_seed(int(cfg.seed))
    out = Path(out_dir) if out_dir is not None else Path(HydraConfig.get().runtime.output_dir)
    run = open_live(cfg, out)
    try:
        times, _ = stream_frames(run)
        final, answers = finish_stream(cfg, run, times)
    finally:
        run.logger.close()
    t0 = time.perf_counter()  # after the stream: scoring is no part of its latency
    scores = _score(cfg, run.mapper, final, run.scene)
    score_s = time.perf_counter() - t0
    metrics = live_metrics(
        run, final, times, threads, scores, {"score_s": round(score_s, 3), "answers": answers}
    )
    run.folder.write_status(run.num_frames, run.num_frames, final, answers, done=True)
    run.folder.write_metrics(metrics)
    print_summary(metrics, scores, out)
    return metrics


register_configs()


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="live")
def _hydra_main(cfg: DictConfig) -> None:
    guarded_main("ovmap-live", lambda: run_live(cfg))


def main() -> None:
    """Console entry point `ovmap-live` (Hydra parses the command line)."""
    report_hydra_errors()
    _hydra_main()


if __name__ == "__main__":
    main()
