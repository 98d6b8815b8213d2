"""`ovmap-view`: an instance map in the browser (a local viser page).

::

    ovmap-view                                      # the newest run under ./outputs (the demo's)
    ovmap-view outputs/2026-12-23/10-00-00          # a run folder: every scene's map
    ovmap-view outputs/.../maps/scene0011_00.npz    # one map
    ovmap-view outputs/live/2026-12-23/10-00-00     # a live run: follows its snapshots
    ovmap-view RUN --host 0.0.0.0 --port 8081        # reachable from other machines

The cloud can be coloured by RGB, instance, ground truth, errors (matched pairs alike on both
sides, false positives red, missed GT purple: ``ovmap.compare``) or semantic label; point size
and instance-score filters; the instance list; a click on the cloud (or an instance id) shows
the instance's best-view crop and frame; a text box runs ``InstanceMap.query`` (needs CLIP
features and the map's CLIP model in the local cache); camera frusta on demand. The scene's
ground truth and frames come from the dataset the map's config names.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ovmap.errors import OvmapError
from ovmap.utils.cli import fail

PROG = "ovmap-view"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Show an ovmap instance map in a browser.")
    p.add_argument(
        "path",
        type=Path,
        nargs="?",
        default=None,
        help="a run folder, a map (.npz) or a live run's folder (default: the newest run "
        "under ./outputs, e.g. the demo's)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free)")
    p.add_argument("--point-size", type=float, default=0.02, help="metres (default 0.02)")
    p.add_argument("--top-k", type=int, default=5, help="hits per query (default 5)")
    p.add_argument(
        "--poll", type=float, default=1.0, help="seconds between live snapshot checks (default 1)"
    )
    return p


def latest_run(root: Path = Path("outputs")) -> Path | None:
    """The newest run folder under ``root`` (``ovmap``'s ``outputs/<date>/<time>`` and
    ``ovmap-live``'s ``outputs/live/<date>/<time>``): the one with maps or a live snapshot
    modified last, or None."""
    runs = [
        d
        for pattern in ("*/*", "live/*/*")
        for d in root.glob(pattern)
        if d.is_dir() and ((d / "maps").is_dir() or (d / "live").is_dir())
    ]
    return max(runs, key=lambda d: d.stat().st_mtime, default=None)


def main(argv: list[str] | None = None, serve_for: float | None = None) -> int:
    """Runs the viewer until Ctrl-C; returns the exit status (0 ok, 2 on a usage or input error).

    Args:
        argv: arguments (None = ``sys.argv[1:]``).
        serve_for: seconds to serve before returning (tests); None = until interrupted.
    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if not 0 <= args.port < 65536:
        return fail(PROG, f"--port must be in 0..65535; got {args.port}")
    if args.top_k < 1:
        return fail(PROG, f"--top-k must be >= 1; got {args.top_k}")
    if not args.point_size > 0 or not args.poll > 0:
        return fail(PROG, "--point-size and --poll must be > 0")
    if args.path is None:
        args.path = latest_run()
        if args.path is None:
            return fail(PROG, "no run under ./outputs: name a run folder or map (ovmap-view PATH)")
    from ovmap.view.app import Viewer
    from ovmap.view.source import ViewSource

    try:
        source = ViewSource(args.path)
        viewer = Viewer(source, args.host, args.port, args.point_size, args.top_k, args.poll)
    except OvmapError as exc:
        return fail(PROG, str(exc))
    except OSError as exc:  # the address cannot be bound (a taken port: viser takes the next)
        return fail(PROG, f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}")
    if args.port and viewer.port != args.port:
        print(f"{PROG}: port {args.port} is taken; using {viewer.port}")
    print(f"{PROG}: serving {args.path} at {viewer.url} (Ctrl-C stops)", flush=True)
    try:
        if serve_for is None:
            while True:
                time.sleep(3600)
        time.sleep(serve_for)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
