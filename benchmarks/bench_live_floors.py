"""Live mapping without a prior, per frame: growing the cloud and rendering its depth beside their floors.

The ScanNet-format scene of ``bench_pipeline.py`` (written by it first: 150 frames of 640×480)
streams through the ``LiveMapper`` that ``ovmap-live experiment=live_no_prior`` builds
(``ovmap.live.cli.live_mapper``; masks given, colour decoded before each frame is timed),
single-threaded. Each frame's own calls are timed where the mapper makes them, on the cloud as
it has grown, each the best of ``--repeat`` runs on the same input (``integrate`` on copies of
the cloud), beside the *floor* of each: the one step any implementation has to do, done by the
fastest routine at hand with nothing around it:

- **integrate** (``VoxelCloud.integrate``: the frame's depth into the cloud): every strided
  depth pixel read, tested, unprojected to the world (float64) and its voxel key looked up in
  the cloud's hash table of keys (skipped where the pixel before it had the same key). What the
  floor leaves out is what integrate adds: the weighted sums of each sample (position, view
  direction, colour) into its voxel, and making the new voxels. A second floor is that pass
  alone (``VoxelCloud._bin_frame``, the numba kernel's loop over the pixels, sums included):
  what integrate adds to it is finding the frame's voxels in the cloud, making the new ones and
  adding the frame's sums to the cloud's.
- **render** (``DepthStage.synthetic`` of the cloud in this camera: the splat of
  ``live_no_prior``, square splats of the voxel size and a closing, no normals), twice a frame:
  before integrate (the surface the cloud already shows, ``known``) and after it (the depth
  the lift gets). Two floors: the splat kernel alone (``splat_frame`` with the same settings on
  ready arrays: what the stage adds around it), and one pixel per point (``splat_frame`` with
  radius 0 and no closing: every point projected and z-buffered once, what any point render
  reads and writes).
- **scoring** (``ovmap.live.mapper.observed_points``, which ``ovmap-live`` and
  ``experiments/live_quality.py`` run once after the stream, outside the frame loop): per frame
  of the scene, the frame read from disk, ``depth_visible`` on the scene's points, and its floor:
  every point projected (float64) and the depth under it tested, in one numba pass.

Also per frame: the whole ``add`` (less the benchmark's own repeats and floors) and, where the
experiment fuses a mesh beside the cloud (``live.mesh``), that fusion (the lift and the merge
push are the rest). ``--experiment`` names another (``live_no_prior_cloud``: the map on the
cloud; ``ovmap_paper,live_no_prior``: the paper's stages), ``--overrides`` changes the config
(e.g. ``live.cloud.voxel=0.02``). Prints a table and writes JSON with every frame's figures.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 .venv/bin/python benchmarks/bench_live_floors.py \\
        [--frames 150] [--repeat 3] [--cloud-backend auto|numba|torch] [--experiment live_no_prior] \\
        [--overrides KEY=VALUE ...] \\
        [--out benchmarks/results/bench_live_floors.json]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from ovmap.ops import voxelmap_numba  # noqa: E402


@numba.njit(cache=True, nogil=True, error_model="numpy")
def unproject_and_find(depth, stride, max_depth, fx, fy, cx, cy, R, t, voxel, table):
    """The integrate floor: how many strided depth samples fall in a voxel of ``table``."""
    h, w = depth.shape
    off = voxelmap_numba.OFFSET
    bits = voxelmap_numba.BITS
    found, last, hit = 0, -2, False
    for y in range(0, h, stride):
        for x in range(0, w, stride):
            z = np.float64(depth[y, x])
            if not (z > 0 and z <= max_depth):
                continue
            c0, c1 = (x - cx) / fx * z, (y - cy) / fy * z
            w0 = c0 * R[0, 0] + c1 * R[0, 1] + z * R[0, 2] + t[0]
            w1 = c0 * R[1, 0] + c1 * R[1, 1] + z * R[1, 2] + t[1]
            w2 = c0 * R[2, 0] + c1 * R[2, 1] + z * R[2, 2] + t[2]
            key = (
                ((np.int64(np.floor(w0 / voxel)) + off) << (2 * bits))
                | ((np.int64(np.floor(w1 / voxel)) + off) << bits)
                | (np.int64(np.floor(w2 / voxel)) + off)
            )
            if key != last:
                hit = table[voxelmap_numba.find_slot(table, key), 0] == key
                last = key
            found += hit
    return found


@numba.njit(cache=True, nogil=True, error_model="numpy")
def seen_by_frame(points, R, t, fx, fy, cx, cy, depth, tolerance, seen):
    """The scoring floor: marks in ``seen`` the float64 points ``depth`` (H, W) sees."""
    h, w = depth.shape
    for i in range(points.shape[0]):
        dx, dy, dz = points[i, 0] - t[0], points[i, 1] - t[1], points[i, 2] - t[2]
        z = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if not z > 0:
            continue
        u = np.rint(fx * (R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz) / z + cx)
        v = np.rint(fy * (R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz) / z + cy)
        if u >= 0 and u < w and v >= 0 and v < h:
            d = np.float64(depth[int(v), int(u)])
            if d > 0 and abs(d - z) <= tolerance:
                seen[i] = True


def _warm_floors() -> None:
    """Loads the floor kernels once (numba), so a first timed call is not their compilation."""
    eye, zero = np.eye(3), np.zeros(3)
    table = voxelmap_numba.empty_table(4)
    unproject_and_find(
        np.ones((2, 2), np.float32), 1, 4.0, 1.0, 1.0, 0.5, 0.5, eye, zero, 0.03, table
    )
    points = np.ones((1, 3), np.float64)
    seen = np.zeros(1, np.bool_)
    seen_by_frame(points, eye, zero, 1.0, 1.0, 0.5, 0.5, np.ones((2, 2), np.float32), 0.05, seen)


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _table_of(cloud) -> np.ndarray:
    """The cloud's voxel keys as a hash table (its own with the numba backend)."""
    if cloud.backend == "numba":
        return cloud._table.numpy()
    size = 1024
    while size < 2 * cloud.num_points:
        size *= 2
    table = voxelmap_numba.empty_table(size)
    voxelmap_numba.insert(table, cloud._keys.numpy(), cloud._ids.numpy())
    return table


class _Timed:
    """Wraps a mapper's cloud and depth stage: times each integrate and render of a frame (best
    of ``repeat``) and its floors, on the same input."""

    def __init__(self, live, repeat: int):
        from ovmap.ops.voxelmap import VoxelCloud

        self.cloud, self.stage, self.repeat = live.cloud, live.pipeline.depth, repeat
        self.frame: dict = {}
        self.probe = None
        integrate, synthetic = self.cloud.integrate, self.stage.synthetic

        def timed_integrate(depth, K, cam_to_world, rgb=None, rgb_K=None, known=None):
            begin = time.perf_counter()
            cloud = self.cloud
            args = (depth, K, cam_to_world, rgb, rgb_K, known)
            best = float("inf")
            for _ in range(repeat - 1):
                trial = copy.deepcopy(cloud)
                start = time.perf_counter()
                VoxelCloud.integrate(trial, *args)
                best = min(best, time.perf_counter() - start)
            table = _table_of(cloud)
            pose = cam_to_world.double()
            k = K.double()
            floor_args = (
                depth.contiguous().numpy(), cloud.stride, cloud.max_depth,
                float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                pose[:3, :3].contiguous().numpy(), pose[:3, 3].contiguous().numpy(),
                cloud.voxel, table,
            )  # fmt: skip
            floor = _best(lambda: unproject_and_find(*floor_args), repeat)
            if self.probe is None:  # the kernel's pass alone, on a cloud of the same settings
                self.probe = VoxelCloud(
                    cloud.voxel, cloud.stride, cloud.max_depth, "cpu", cloud.surface_tol, "numba"
                )
            binning = _best(lambda: self.probe._bin_frame(*args), repeat)
            start = time.perf_counter()
            self._extra(start - begin)
            made = integrate(*args)
            best = min(best, time.perf_counter() - start)
            self.frame.update(
                points_before=cloud.num_points - made,
                points_made=made,
                integrate_ms=1000 * best,
                integrate_floor_ms=1000 * floor,
                integrate_binning_ms=1000 * binning,
            )
            return made

        def timed_synthetic(points, frames):
            out = synthetic(points, frames)
            begin = time.perf_counter()
            which = "render_lift" if "integrate_ms" in self.frame else "render_known"
            seconds = _best(lambda: synthetic(points, frames), repeat)
            kernel, one_pixel = self._render_floors(points, frames[0])
            self.frame.update(
                {
                    f"{which}_ms": 1000 * seconds,
                    f"{which}_kernel_ms": 1000 * kernel,
                    f"{which}_one_pixel_ms": 1000 * one_pixel,
                    f"{which}_points": int(points.shape[0]),
                }
            )
            self._extra(time.perf_counter() - begin)
            return out

        self.cloud.integrate = timed_integrate
        self.stage.synthetic = timed_synthetic
        mesh = getattr(live, "mesh", None)
        if mesh is not None:  # the TSDF fused beside the cloud: timed once, no floor
            fuse = mesh.integrate

            def timed_fuse(*args, **kwargs):
                start = time.perf_counter()
                out = fuse(*args, **kwargs)
                self.frame["mesh_integrate_ms"] = 1000 * (time.perf_counter() - start)
                return out

            mesh.integrate = timed_fuse

    def _extra(self, seconds: float) -> None:
        """Time this wrapper spent beside the mapper's own call (repeats, floors)."""
        self.frame["extra_s"] = self.frame.get("extra_s", 0.0) + seconds

    def _render_floors(self, points, frame) -> tuple[float, float]:
        from ovmap.ops.render import _NO_ROWS
        from ovmap.ops.splat_numba import splat_frame

        stage = self.stage
        spacing, _ = stage._cloud(points)
        h, w = frame.image_size
        pose, k = frame.cam_to_world.double().numpy(), frame.K.double().numpy()
        pts = points.contiguous().numpy()
        depth, index = np.empty((h, w), np.float32), np.empty((h, w), np.int64)
        radius = np.float32(stage.splat_scale * spacing)

        def splat(r: np.float32, close: bool) -> None:
            splat_frame(
                pts, np.ascontiguousarray(pose[:3, :3]), np.ascontiguousarray(pose[:3, 3]),
                k[0, 0], k[1, 1], k[0, 2], k[1, 2], h, w, r, 0, stage.max_radius_px,
                np.float32(0.05), close, False, False, _NO_ROWS, r, r, depth, index,
            )  # fmt: skip

        kernel = _best(lambda: splat(radius, stage.close), self.repeat)
        one_pixel = _best(lambda: splat(np.float32(0.0), False), self.repeat)
        return kernel, one_pixel


def live_no_prior_config(overrides: list[str] = (), experiment: str = "live_no_prior"):
    """``conf/live.yaml`` as ``ovmap-live experiment=<experiment> device=cpu`` composes it, with
    ``overrides`` (e.g. ``live.cloud.voxel=0.02``); ``experiment`` may list several
    (``ovmap_paper,live_no_prior``). The scene comes in built."""
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("live", [f"experiment=[{experiment}]", "device=cpu", *overrides])


def _stream(cfg, scene, segmenter, frames: int, repeat: int):
    from ovmap.live.cli import live_mapper

    def mapper():
        return live_mapper(cfg)

    warm = mapper()  # numba kernels load once
    for i in range(4):
        warm.add(scene.frames[i], segmenter(scene.frames[i]))
    del warm
    live = mapper()
    timed = _Timed(live, repeat)
    rows = []
    for i in range(min(frames, len(scene.frames))):
        frame = scene.frames[i]
        masks = segmenter(frame)
        frame.rgb  # noqa: B018 - the colour decoded before the frame is timed
        timed.frame = {"frame": i}
        start = time.perf_counter()
        live.add(frame, masks)
        elapsed = time.perf_counter() - start
        timed.frame["add_ms"] = 1000 * (elapsed - timed.frame.pop("extra_s", 0.0))
        rows.append(timed.frame)
        if (i + 1) % 25 == 0:
            print(f"frame {i + 1}: {live.cloud.num_points} points", file=sys.stderr)
    return rows, live.cloud.num_points


def _scoring(scene, frames: int, repeat: int, tolerance: float = 0.05) -> dict:
    """``observed_points`` whole, and per frame its read, its ``depth_visible`` and the floor."""
    from ovmap.live.mapper import observed_points
    from ovmap.ops.lift import depth_visible

    n = min(frames, len(scene.frames))
    start = time.perf_counter()
    observed_points(scene, tolerance)
    whole = time.perf_counter() - start
    points = scene.points.to(torch.float64)
    pts = points.numpy()
    seen = np.zeros(points.shape[0], np.bool_)
    read, test, floor, differ = [], [], [], 0
    for i in range(0, n, max(1, n // 10)):  # ten frames spread over the scan
        read.append(_best(lambda i=i: scene.frames[i].depth, repeat))
        f = scene.frames[i]
        pose, k = f.cam_to_world.to(torch.float64), f.K
        batch = (points, k[None], pose[None], f.depth[None], tolerance)
        test.append(_best(lambda batch=batch: depth_visible(*batch), repeat))
        p, kk = pose.numpy(), k.double().numpy()
        args = (
            pts, np.ascontiguousarray(p[:3, :3]), np.ascontiguousarray(p[:3, 3]),
            kk[0, 0], kk[1, 1], kk[0, 2], kk[1, 2], f.depth.numpy(), tolerance, seen,
        )  # fmt: skip
        floor.append(_best(lambda args=args: seen_by_frame(*args), repeat))
        seen[:] = False
        seen_by_frame(*args)
        differ += int((depth_visible(*batch)[0][0].numpy() != seen).sum())
    return {
        "frames": len(scene.frames),
        "points": int(points.shape[0]),
        "observed_points_s": round(whole, 3),
        "per_frame_ms": round(1000 * whole / len(scene.frames), 2),
        "read_ms": round(1000 * float(np.mean(read)), 2),
        "depth_visible_ms": round(1000 * float(np.mean(test)), 2),
        "floor_ms": round(1000 * float(np.mean(floor)), 3),
        "floor_points_differing": differ,  # over the timed frames: pixel-boundary roundings
    }


def main() -> None:
    from bench_pipeline import read_scannet_format_scene

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs each")
    parser.add_argument("--cloud-backend", default="auto", help="VoxelCloud backend")
    parser.add_argument(
        "--experiment",
        default="live_no_prior",
        help="the experiment(s), e.g. live_no_prior_cloud or ovmap_paper,live_no_prior",
    )
    parser.add_argument(
        "--overrides", nargs="*", default=[], help="config overrides, e.g. live.mesh=null"
    )
    parser.add_argument(
        "--scene-root",
        type=Path,
        default=Path(tempfile.gettempdir()) / "ovmap_bench_scannet_format",
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "bench_live_floors.json"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    _warm_floors()
    scene, segmenter, info = read_scannet_format_scene(args.scene_root)
    segmenter.prepare(scene)
    overrides = [f"live.cloud.backend={args.cloud_backend}", *args.overrides]
    live_cfg = live_no_prior_config(overrides, args.experiment)
    load_before = os.getloadavg()
    rows, final_points = _stream(live_cfg, scene, segmenter, args.frames, args.repeat)
    scoring = _scoring(scene, args.frames, args.repeat)

    def mean(key: str) -> float:
        values = [r[key] for r in rows if key in r]
        return float(np.mean(values)) if values else float("nan")

    table = [
        ("integrate", "integrate_ms", "integrate_floor_ms",
         "unproject the strided depth pixels, find their voxel keys in the cloud's hash table"),
        ("integrate", "integrate_ms", "integrate_binning_ms",
         "its pixel pass alone: the floor + every sample's weighted sums into its voxel"),
        ("render, known surface", "render_known_ms", "render_known_kernel_ms",
         "the splat kernel alone, same settings"),
        ("render, known surface", "render_known_ms", "render_known_one_pixel_ms",
         "every point projected and z-buffered into one pixel"),
        ("render, depth of the lift", "render_lift_ms", "render_lift_kernel_ms",
         "the splat kernel alone, same settings"),
        ("render, depth of the lift", "render_lift_ms", "render_lift_one_pixel_ms",
         "every point projected and z-buffered into one pixel"),
    ]  # fmt: skip
    summary = [
        {
            "step": name,
            "ms": round(mean(key), 3),
            "floor_ms": round(mean(fkey), 3),
            "ratio": round(mean(key) / mean(fkey), 2),
            "floor": what,
        }
        for name, key, fkey, what in table
    ]
    summary.append(
        {
            "step": "scoring (observed_points), per scene frame",
            "ms": scoring["depth_visible_ms"],
            "floor_ms": scoring["floor_ms"],
            "ratio": round(scoring["depth_visible_ms"] / scoring["floor_ms"], 2),
            "floor": "project every scene point, test the depth under it (numba)",
        }
    )
    print(
        f"scene {info['scene']}: {len(rows)} frames of {info['depth_size'][0]}x"
        f"{info['depth_size'][1]}, cloud {final_points} points "
        f"at the end; {args.cloud_backend} cloud backend; ms a frame, mean over the frames of "
        f"the best of {args.repeat}; 1 thread"
    )
    print(f"{'step':44} {'ms':>8} {'floor ms':>9} {'× floor':>8}  floor")
    for r in summary:
        print(f"{r['step']:44} {r['ms']:8.2f} {r['floor_ms']:9.3f} {r['ratio']:8.2f}  {r['floor']}")
    add = [r["add_ms"] for r in rows]
    own = mean("integrate_ms") + mean("render_known_ms") + mean("render_lift_ms")
    fuse = mean("mesh_integrate_ms")
    print(
        f"add: mean {np.mean(add):.1f} ms, p50 {np.percentile(add, 50):.1f}, p95 "
        f"{np.percentile(add, 95):.1f}; of it integrate + both renders {own:.1f} ms"
        + ("" if np.isnan(fuse) else f", the mesh's TSDF fusion {fuse:.1f} ms")
        + " (the rest: the lift and the merge push)"
    )
    print(
        f"scoring after the stream: observed_points {scoring['observed_points_s']:.2f} s for the "
        f"scene's {scoring['frames']} frames ({scoring['per_frame_ms']:.1f} ms a frame: read "
        f"{scoring['read_ms']:.1f}, depth_visible {scoring['depth_visible_ms']:.1f}) on "
        f"{scoring['points']} points"
    )
    report = {
        "benchmark": "live mapping without a prior: integrate and render beside their floors (CPU)",
        "machine": {
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "numba_threads": numba.get_num_threads(),
            "python": platform.python_version(),
            "load_average_before": [round(x, 2) for x in load_before],
            "load_average_after": [round(x, 2) for x in os.getloadavg()],
        },
        "scene": info,
        "cloud_backend": args.cloud_backend,
        "experiment": args.experiment,
        "overrides": args.overrides,
        "repeat": args.repeat,
        "summary": summary,
        "add_ms": {
            "mesh_integrate_mean": None if np.isnan(fuse) else round(fuse, 2),
            "mean": round(float(np.mean(add)), 2),
            "p50": round(float(np.percentile(add, 50)), 2),
            "p95": round(float(np.percentile(add, 95)), 2),
        },
        "scoring": scoring,
        "frames": [
            {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()} for r in rows
        ],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
