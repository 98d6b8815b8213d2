"""The bad-input matrix: what a new user can get wrong, one row each, against
`ovmap` (ScanNet, own-folder and Replica layouts, config values, run folders), `ovmap-eval` and
`ovmap-query`.

Every row copies one small valid dataset (built once per module), breaks one thing and runs the
tool. A row expects one of:

- ``clear``: exit 2, a ``<tool>: error: `` line naming the offending file (or, for a config
  value, the option), no ``Traceback`` / ``Error executing job``, and nothing a later run would
  trust left in the run folder (``metrics.json``, ``manifests/*.json``, ``benchmark/<scene>.txt``),
  no ``--out`` JSON (eval) and no PNG (query);
- ``skip``: a documented skip: exit 0 and a warning line on stderr naming the file (a log line,
  not a raw ``UserWarning``);
- ``ok``: the input is fine (or a run folder is repaired on rerun): exit 0 plus the row's check.

Rows state the target behaviour; the tests print the matrix's counts at the end of
the session (``tests/conftest.py``). ``ovmap`` runs in-process (``ovmap.run.main`` with
``sys.argv`` patched, output captured at the file descriptors, warnings shown as the interpreter
shows them); ``test_console_script_agrees`` reruns a few rows through the real console scripts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import eval.cli
import ovmap.query_cli
import ovmap.run
from ovmap.data.plyio import read_ply, write_ply
from ovmap.data.types import ListFrameSource
from ovmap.map import InstanceMap
from ovmap.segment2d import write_masks2d
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
from ovmap.testing import (
    root_log_handlers_kept,
    write_folder_scene,
    write_replica_scene,
    write_scannet_scene,
)

SCENE = "synthetic_tiny_s0"
SPACING = 0.05  # mesh vertex spacing (m): ≈33k vertices, each run a few seconds at most
FRAMES = 4  # frame stems 0..3 (ScanNet), 000000..000003 (folder), frame000000.. (Replica)
RUN = "ovmap-run"  # the run folder's name, distinctive enough to find in a message
TRUSTED = ("metrics.json", "manifests/*.json", "benchmark/{scene}.txt")
OTHER_CONFIG = "postprocess.min_points=1500"  # fewer instances than the module's run: stale masks
CHANNELS = 8  # CLIP feature channels of the query rows' map

# --------------------------------------------------------------------------------------------
# running the tools


@dataclass
class Result:
    code: int
    out: str
    err: str

    def tail(self) -> str:
        return (
            f"--- exit {self.code}; stderr (end) ---\n{self.err[-2500:]}\n"
            f"--- stdout (end) ---\n{self.out[-1200:]}"
        )


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Shows a warning as the interpreter does (the console scripts run without pytest)."""
    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _call(fn: Callable[[], object]) -> int:
    """Runs a console entry point in-process, as the interpreter would: its exit code.

    The root logger's handlers (Hydra replaces them on each run) are put back afterwards, so
    no handler outlives the row's captured stream or run folder."""
    with root_log_handlers_kept():
        return _call_with_warnings(fn)


def _call_with_warnings(fn: Callable[[], object]) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        for quiet in (
            DeprecationWarning,
            PendingDeprecationWarning,
            ImportWarning,
            ResourceWarning,
        ):
            warnings.filterwarnings("ignore", category=quiet)  # the interpreter's defaults
        warnings.showwarning = _show_warning
        try:
            code = fn()
        except SystemExit as exc:
            code = exc.code
        except Exception:
            traceback.print_exc()
            return 1
    if code is None:
        return 0
    return code if isinstance(code, int) else 1


class InProcess:
    """Runs the three tools in this process; output is read at the file descriptors (``capfd``),
    so Hydra's console log handler (``sys.stdout`` when Hydra configures it per run) is captured
    too: ``rerun-complete-outputs-skip`` fails unless its log line is seen."""

    def __init__(self, capfd, encoder):
        self.capfd, self.encoder = capfd, encoder

    def __call__(self, tool: str, args: list[str]) -> Result:
        self.capfd.readouterr()
        if tool == "ovmap":
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(sys, "argv", ["ovmap", *args])
                code = _call(ovmap.run.main)
        elif tool == "ovmap-eval":
            code = _call(lambda: eval.cli.main(args))
        elif tool == "ovmap-query":
            code = _call(lambda: ovmap.query_cli.main(args, encoder=self.encoder))
        else:
            raise ValueError(tool)
        out, err = self.capfd.readouterr()
        return Result(code, out, err)


class Scripts:
    """Runs the installed console scripts (tests/conftest.py's ``scripts`` fixture); not for
    ``ovmap-query`` rows, which need the injected text encoder."""

    def __init__(self, scripts):
        self.scripts = scripts

    def __call__(self, tool: str, args: list[str]) -> Result:
        proc = self.scripts.run(tool, *args, ok=False, timeout=300)
        return Result(proc.returncode, proc.stdout, proc.stderr)


class FixedEncoder:
    """A stand-in CLIP text encoder: every text → the same unit vector."""

    def encode_text(self, texts):
        return torch.ones(len(texts), CHANNELS) / math.sqrt(CHANNELS)


# --------------------------------------------------------------------------------------------
# the datasets, built once


@dataclass
class World:
    """The module's valid inputs: one tiny scene in three layouts, a finished run, two maps."""

    root: Path  # scannet/, folder/, replica/, query/, ovmap-run/
    K: torch.Tensor  # (3, 3) the frames' intrinsics (colour = depth, 320×240)


def scannet_args(data: Path, run: Path) -> list[str]:
    return [
        "dataset=scannet",
        f"dataset.root={data}/scannet",
        f"dataset.scenes=[{SCENE}]",
        "dataset.split=null",
        "dataset.frame_stride=1",
        "segmenter=precomputed",
        f"hydra.run.dir={run}",
        "pictures=false",
        "export_benchmark=true",
    ]


def folder_args(data: Path, run: Path) -> list[str]:
    return [
        "dataset=folder",
        f"dataset.root={data}/folder",
        f"dataset.scenes=[{SCENE}]",
        "segmenter=precomputed",
        f"hydra.run.dir={run}",
        "pictures=false",
        "export_benchmark=true",
    ]


def replica_args(data: Path, run: Path, K: torch.Tensor) -> list[str]:
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return [
        "dataset=replica",
        f"dataset.root={data}/replica",
        f"dataset.scenes=[{SCENE}]",
        "dataset.frame_stride=1",
        "dataset.width=320",
        "dataset.height=240",
        f"dataset.fx={fx!r}",
        f"dataset.fy={fy!r}",
        f"dataset.cx={cx!r}",
        f"dataset.cy={cy!r}",
        "segmenter=precomputed",
        f"hydra.run.dir={run}",
        "pictures=false",
        "export_benchmark=true",
    ]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    root = tmp_path_factory.mktemp("matrix")
    scene = make_synthetic_scene("tiny", seed=0, frames=FRAMES, spacing=SPACING)
    scene = dataclasses.replace(  # rendered once, not once per writer
        scene, frames=ListFrameSource([scene.frames[i] for i in range(FRAMES)])
    )
    segmenter = SimulatedSegmenter(noise=0.0)
    masks = [segmenter(scene.frames[i]) for i in range(FRAMES)]
    scannet = write_scannet_scene(scene, root / "scannet")
    folder = write_folder_scene(scene, root / "folder" / SCENE)
    replica = write_replica_scene(scene, root / "replica", name=SCENE)
    for i, m in enumerate(masks):
        write_masks2d(scannet / "masks2d", str(scene.frames[i].index), m)
        write_masks2d(folder / "masks2d", f"{i:06d}", m)
        write_masks2d(replica / "masks2d", f"frame{i:06d}", m)
    # the finished run that run-folder, eval and query rows start from
    run = root / RUN
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["ovmap", *scannet_args(root, run)])
        code = _call(ovmap.run.main)
    assert code == 0 and (run / "metrics.json").is_file(), "the module's valid run failed"
    query = root / "query"
    query.mkdir()
    shutil.copy(run / "maps" / f"{SCENE}.npz", query / "plain.npz")
    imap = InstanceMap.load(run / "maps" / f"{SCENE}.npz")
    g = torch.Generator().manual_seed(0)
    imap.features = torch.nn.functional.normalize(
        torch.randn(imap.num_instances, CHANNELS, generator=g), dim=1
    )
    imap.save(query / "clip.npz")
    return World(root, scene.frames[0].K.clone())


# --------------------------------------------------------------------------------------------
# one row's folder


class Case:
    """A row's copy of the inputs under ``tmp_path``; paths are formatted with its keys:
    ``{data}`` (the copied inputs), ``{run}`` (the run folder), ``{out}`` (a folder for outputs), ``{scene}``, and the scene
    folders ``{sd}`` (ScanNet), ``{fd}`` (own folder), ``{rd}`` (Replica), relative to tmp_path."""

    def __init__(self, tmp: Path, world: World, runner):
        self.tmp, self.world, self.runner = tmp, world, runner
        self.data, self.run, self.out = tmp / "data", tmp / RUN, tmp / "out"
        self.out.mkdir()
        self.keys = {
            "data": str(self.data),
            "run": str(self.run),
            "out": str(self.out),
            "scene": SCENE,
            "sd": f"data/scannet/scans/{SCENE}",
            "fd": f"data/folder/{SCENE}",
            "rd": f"data/replica/{SCENE}",
            "bench": f"{RUN}/benchmark",
        }

    def fmt(self, text: str) -> str:
        return text.format(**self.keys)

    def path(self, rel: str) -> Path:
        return self.tmp / self.fmt(rel)

    def copy(self, what: str) -> None:
        src = self.world.root / what
        dst = self.run if what == RUN else self.data / what
        shutil.copytree(src, dst, symlinks=True)

    def base_args(self, base: str) -> list[str]:
        if base == "scannet":
            return scannet_args(self.data, self.run)
        if base == "rerun":  # a copy of the module's finished run, on the module's own inputs
            return scannet_args(self.world.root, self.run)
        if base == "folder":
            return folder_args(self.data, self.run)
        if base == "replica":
            return replica_args(self.data, self.run, self.world.K)
        if base == "synthetic":
            return [
                "dataset.preset=tiny",
                "+dataset.preset_overrides.frames=3",
                f"hydra.run.dir={self.run}",
                "pictures=false",
            ]
        if base == "eval":
            bench = self.run / "benchmark"
            return [
                *("--pred-dir", str(bench), "--gt-dir", str(bench / "gt")),
                *("--benchmark", "class_agnostic", "--out", str(self.out / "eval.json")),
            ]
        return []  # ovmap-query rows give their whole command line

    def tool(self, tool: str, args: list[str]) -> Result:
        return self.runner(tool, args)

    def ovmap(self, base: str = "scannet", *extra: str) -> Result:
        return self.tool("ovmap", merge_args(self.base_args(base), [self.fmt(a) for a in extra]))

    def eval_bench(self) -> Result:
        return self.tool("ovmap-eval", self.base_args("eval"))


def merge_args(base: list[str], extra: list[str]) -> list[str]:
    """``base`` with ``extra`` appended; a Hydra ``key=value`` in ``extra`` replaces ``base``'s."""
    keys = {a.split("=", 1)[0].lstrip("+~") for a in extra if "=" in a and not a.startswith("-")}
    kept = [a for a in base if a.split("=", 1)[0].lstrip("+~") not in keys or "=" not in a]
    return kept + extra


# --------------------------------------------------------------------------------------------
# mutations (each takes the row's Case)


def rm(rel: str):
    def go(c: Case) -> None:
        p = c.path(rel)
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()

    return go


def write(rel: str, content: str | bytes):
    def go(c: Case) -> None:
        p = c.path(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(content if isinstance(content, bytes) else content.encode())

    return go


def rename(rel: str, new_name: str):
    def go(c: Case) -> None:
        p = c.path(rel)
        p.rename(p.with_name(new_name))

    return go


def drop_faces(rel: str):
    """Rewrites a PLY mesh as a bare cloud (its vertices and colours, no faces)."""

    def go(c: Case) -> None:
        mesh = read_ply(c.path(rel))
        write_ply(c.path(rel), mesh.points, mesh.colors, None)

    return go


def truncate(rel: str, keep: float = 0.5):
    def go(c: Case) -> None:
        p = c.path(rel)
        data = p.read_bytes()
        p.write_bytes(data[: int(len(data) * keep)])

    return go


def edit_text(rel: str, fn: Callable[[str], str]):
    def go(c: Case) -> None:
        p = c.path(rel)
        p.write_text(fn(p.read_text()))

    return go


def edit_matrix(rel: str, fn: Callable[[np.ndarray], np.ndarray]):
    """Rewrites a whitespace matrix file (pose, intrinsics) through ``fn`` (float64 in, out)."""

    def go(c: Case) -> None:
        p = c.path(rel)
        m = np.array(p.read_text().split(), dtype=np.float64)
        side = math.isqrt(m.size)
        m = fn(m.reshape(side, side).copy())
        p.write_text("\n".join(" ".join(repr(float(v)) for v in r) for r in m) + "\n")

    return go


def edit_json(rel: str, fn: Callable[[object], object]):
    def go(c: Case) -> None:
        p = c.path(rel)
        p.write_text(json.dumps(fn(json.loads(p.read_text()))))

    return go


def resize_image(rel: str, size: tuple[int, int]):
    """Resizes an image file (nearest, mode kept) to ``size`` (W, H)."""

    def go(c: Case) -> None:
        p = c.path(rel)
        with Image.open(p) as im:
            out = im.resize(size, Image.NEAREST)
        out.save(p, format="JPEG" if p.suffix == ".jpg" else "PNG")

    return go


def recolor_png(rel: str, mode: str):
    """Rewrites a 16-bit PNG as ``mode`` (``RGB``, ``L``), as an image editor would save it."""

    def go(c: Case) -> None:
        p = c.path(rel)
        with Image.open(p) as im:
            arr = np.array(im).astype(np.float64)
        grey = np.clip(arr / max(arr.max(), 1) * 255, 0, 255).astype(np.uint8)
        Image.fromarray(grey).convert(mode).save(p, format="PNG")

    return go


def move_out_and_link(rel: str, outside_rel: str):
    """Moves a file outside its folder and leaves a symlink to it in its place."""

    def go(c: Case) -> None:
        p, q = c.path(rel), c.path(outside_rel)
        q.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(p, q)
        p.symlink_to(q)

    return go


def nan_vertex(rel: str, vertex: int = 5):
    """Rewrites a PLY mesh with one vertex's x NaN (faces and colours kept)."""

    def go(c: Case) -> None:
        mesh = read_ply(c.path(rel))
        points = mesh.points.clone()
        points[vertex, 0] = float("nan")
        write_ply(c.path(rel), points, mesh.colors, mesh.faces)

    return go


def zero_depth(rel: str):
    """Rewrites a 16-bit depth PNG with every pixel 0 (no depth)."""

    def go(c: Case) -> None:
        p = c.path(rel)
        with Image.open(p) as im:
            size = im.size
        Image.fromarray(np.zeros(size[::-1], dtype=np.uint16)).save(p, format="PNG")

    return go


def copy_scene_as(rel: str, new_name: str):
    """Copies a scene folder beside itself under another name."""

    def go(c: Case) -> None:
        p = c.path(rel)
        shutil.copytree(p, p.with_name(new_name), symlinks=True)

    return go


PRECIOUS = "out/precious.txt"  # a file outside the run folder that a tampered manifest lists


def list_in_manifest(name: str | Callable[[Case], str]):
    """Writes ``PRECIOUS`` and adds ``name`` (formatted) to the scene's manifest, as a hostile
    copy of a finished run could."""

    def go(c: Case) -> None:
        write(PRECIOUS, "not the run's\n")(c)
        listed = c.fmt(name(c) if callable(name) else name)
        record = {"size": 14, "sha1": "0" * 40}
        edit_json(
            f"{RUN}/manifests/{{scene}}.json",
            lambda d: {**d, "files": {**d["files"], listed: record}},
        )(c)

    return go


SHARED_BENCH = "out/bench"  # a benchmark_dir two run folders name


def copy_of_a_run_sharing_its_benchmark_dir(c: Case) -> None:
    """Runs ``original`` with ``benchmark_dir={out}/bench``, then copies it as the row's run
    folder (a run folder copied on a shared disk)."""
    original = c.tmp / "original"
    res = c.ovmap("scannet", f"hydra.run.dir={original}", "benchmark_dir={out}/bench")
    assert res.code == 0, f"the original run failed\n{res.tail()}"
    shutil.copytree(original, c.run, symlinks=True)


def each(rel_glob: str, make: Callable[[str], Callable[[Case], None]]):
    """Applies ``make(rel)`` to every file matching ``rel_glob`` (relative to tmp_path)."""

    def go(c: Case) -> None:
        for p in sorted(c.tmp.glob(c.fmt(rel_glob))):
            make(str(p.relative_to(c.tmp)))(c)

    return go


def steps(*fns: Callable[[Case], None]):
    def go(c: Case) -> None:
        for fn in fns:
            fn(c)

    return go


def scale_rotation(m: np.ndarray) -> np.ndarray:
    m[:3, :3] *= 2.0
    return m


def mirror(m: np.ndarray) -> np.ndarray:
    m[:3, 0] *= -1.0  # det(R) = -1
    return m


def bad_last_row(m: np.ndarray) -> np.ndarray:
    m[3] = [0.0, 0.0, 0.5, 1.0]
    return m


def put(value: float, *index: int) -> Callable[[np.ndarray], np.ndarray]:
    def go(m: np.ndarray) -> np.ndarray:
        m[index] = value
        return m

    return go


def scale_intrinsics(s: float) -> Callable[[np.ndarray], np.ndarray]:
    """K of an image ``s`` times larger (pixel centres at integers)."""

    def go(m: np.ndarray) -> np.ndarray:
        m[0, 0] *= s
        m[1, 1] *= s
        m[0, 2] = (m[0, 2] + 0.5) * s - 0.5
        m[1, 2] = (m[1, 2] + 0.5) * s - 0.5
        return m

    return go


def scene_info(**changes: object) -> Callable[[str], str]:
    """Sets ``key = value`` lines of ScanNet's ``<scene>.txt``."""

    def go(text: str) -> str:
        lines = []
        for line in text.splitlines():
            key = line.partition("=")[0].strip()
            lines.append(f"{key} = {changes[key]}" if key in changes else line)
        return "\n".join(lines) + "\n"

    return go


def scores(fn: Callable[[list], list]) -> Callable[[object], object]:
    return lambda d: {**d, "scores": fn(list(d["scores"]))}


def prediction_line(fn: Callable[[str], str], line: int = 0):
    """Rewrites one line of the benchmark's prediction list."""

    def go(text: str) -> str:
        lines = text.splitlines()
        lines[line] = fn(lines[line])
        return "\n".join(lines) + "\n"

    return go


def mask_path(new: str | Callable[[Case], str]):
    """Points the prediction list's first entry at another mask path; a valid mask file
    (a copy of the first) is placed where ``../x.txt`` would resolve."""

    def go(c: Case) -> None:
        bench = c.run / "benchmark"
        first = bench / "pred_mask" / f"{SCENE}_000.txt"
        shutil.copy(first, c.run / "x.txt")
        target = c.fmt(new(c) if callable(new) else new)
        edit_text(
            f"{RUN}/benchmark/{SCENE}.txt",
            prediction_line(lambda ln: " ".join([target, *ln.split()[1:]])),
        )(c)

    return go


def passwd_from_bench(c: Case) -> str:
    """``../`` enough times from the benchmark folder to reach ``/etc/passwd``."""
    bench = (c.run / "benchmark").resolve()
    return "../" * (len(bench.parts) - 1) + "etc/passwd"


def prior_run(base: str = "scannet", *extra: str):
    """Runs ovmap once (it must succeed) before the row's own run."""

    def go(c: Case) -> None:
        res = c.ovmap(base, *extra)
        assert res.code == 0, f"the row's first, valid run failed\n{res.tail()}"

    return go


def expect(ok: bool, message: str) -> None:
    """Fails the row with ``message`` alone (no assertion rewriting noise around it)."""
    if not ok:
        pytest.fail(message, pytrace=False)


# --------------------------------------------------------------------------------------------
# checks of "ok" rows (and extra checks)


def recomputed_and_scores(c: Case, res: Result) -> None:
    expect("outputs complete, skipped" not in res.out + res.err, "the scene was not recomputed")
    scored = c.eval_bench()
    expect(
        scored.code == 0, f"ovmap-eval over the rerun's benchmark folder failed\n{scored.tail()}"
    )


def was_skipped(c: Case, res: Result) -> None:
    expect("outputs complete, skipped" in res.out + res.err, "a complete scene was recomputed")


def has_metrics(c: Case, res: Result) -> None:
    expect((c.run / "metrics.json").is_file(), "no metrics.json")


def split_ignored(c: Case, res: Result) -> None:
    has_metrics(c, res)
    expect("split 'val' is ignored" in res.err, "no log line saying the split is ignored")


def no_scores_written(c: Case, res: Result) -> None:
    metrics = json.loads((c.run / "metrics.json").read_text())
    expect(metrics["benchmark"] is None, f"a run without GT scored something: {metrics}")


def force_replaces(c: Case, res: Result) -> None:
    again = c.ovmap("rerun", OTHER_CONFIG, "force=true")
    expect(again.code == 0, f"force=true did not replace the outputs\n{again.tail()}")
    bench = c.run / "benchmark"
    listed = {ln.split()[0] for ln in (bench / f"{SCENE}.txt").read_text().splitlines() if ln}
    present = {f"pred_mask/{p.name}" for p in (bench / "pred_mask").glob(f"{SCENE}_*.txt")}
    expect(present == listed, f"stale mask files: {sorted(present - listed)}")


def fixed_rerun(base: str, *fixed: str, restore: str | None = None):
    """After the failure, the corrected run (``fixed`` overrides; ``restore`` = copy that input
    back from the module's valid data) in the same run folder must just run."""

    def go(c: Case, res: Result) -> None:
        left = sorted(p.name for p in c.run.iterdir()) if c.run.is_dir() else []
        ours = [n for n in left if n != ".hydra" and not n.endswith(".log")]  # Hydra's own
        expect(not ours, f"the failed run left {ours}")
        if restore is not None:
            src = c.world.root / c.fmt(restore).removeprefix("data/")
            shutil.copy(src, c.path(restore))
        again = c.ovmap(base, *fixed)
        expect(again.code == 0, f"the fixed rerun failed\n{again.tail()}")
        has_metrics(c, again)

    return go


def precious_survives(c: Case, res: Result) -> None:
    expect(c.path(PRECIOUS).read_text() == "not the run's\n", "the file outside was deleted")
    listed = json.loads(c.path(f"{RUN}/manifests/{{scene}}.json").read_text())["files"]
    kept = [n for n in listed if not Path(n).is_absolute() and not n.startswith("..")]
    gone = [n for n in kept if not (c.run / n).is_file()]
    expect(not gone, f"the refused run deleted the scene's own files {gone}")


def original_survives(c: Case, res: Result) -> None:
    bench = c.path(SHARED_BENCH)
    listing = bench / f"{SCENE}.txt"
    expect(listing.is_file(), "the original's benchmark list was deleted")
    masks = [bench / ln.split()[0] for ln in listing.read_text().splitlines() if ln.strip()]
    gone = [p.name for p in masks if not p.is_file()]
    expect(masks and not gone, f"the original's mask files {gone} were deleted")
    expect((bench / "gt" / f"{SCENE}.txt").is_file(), "the original's GT was deleted")
    args = [
        "--pred-dir",
        str(bench),
        "--gt-dir",
        str(bench / "gt"),
        "--benchmark",
        "class_agnostic",
    ]
    scored = c.tool("ovmap-eval", args)
    expect(scored.code == 0, f"the original's benchmark folder no longer scores\n{scored.tail()}")


# --------------------------------------------------------------------------------------------
# the rows


@dataclass(frozen=True)
class Row:
    """One bad input.

    Attributes:
        id: the test id.
        tool: ``ovmap``, ``ovmap-eval`` or ``ovmap-query``.
        base: the valid command line the row starts from (``Case.base_args``).
        mutate: breaks the copied inputs (None = nothing to break).
        args: extra arguments (Hydra overrides replace the base's of the same key).
        expect: ``clear``, ``skip`` or ``ok``.
        names: the file (relative to tmp_path, with Case keys) the message must name.
        mentions: strings the message must hold (the option and value of a config row).
        copy: what of the module's inputs the row copies (``scannet``, ``folder``, ``replica``,
            ``query``, ``ovmap-run``).
        check: more checks after the run.
        absent: run-folder outputs that must not exist after a failure (default: all trusted).
        category: the matrix's count it goes to; None = from ``expect`` (``refused``: a
            security refusal, a ``clear`` error that keeps files elsewhere safe).
        no_gpu: run as on a machine without a GPU (``torch.cuda.is_available()`` false).
    """

    id: str
    tool: str
    base: str
    mutate: Callable[[Case], None] | None
    args: tuple[str, ...]
    expect: str
    names: str | None = None
    mentions: tuple[str, ...] = ()
    copy: tuple[str, ...] = ()
    check: Callable[[Case, Result], None] | None = None
    absent: tuple[str, ...] = TRUSTED
    category: str | None = None
    no_gpu: bool = False


def scannet(id, mutate, names=None, *args, expect="clear", **kw) -> Row:
    return Row(
        f"scannet-{id}", "ovmap", "scannet", mutate, args, expect, names, copy=("scannet",), **kw
    )


def folder(id, mutate, names=None, *args, expect="clear", **kw) -> Row:
    return Row(
        f"folder-{id}", "ovmap", "folder", mutate, args, expect, names, copy=("folder",), **kw
    )


def replica(id, mutate, names=None, *args, expect="clear", **kw) -> Row:
    return Row(
        f"replica-{id}", "ovmap", "replica", mutate, args, expect, names, copy=("replica",), **kw
    )


def config(
    id, *args, mentions=(), names=None, base="scannet", copy=("scannet",), mutate=None, **kw
):
    return Row(
        f"config-{id}", "ovmap", base, mutate, args, "clear", names, mentions, copy=copy, **kw
    )


def rerun(id, mutate, *args, expect="ok", check=recomputed_and_scores, **kw) -> Row:
    return Row(
        f"rerun-{id}", "ovmap", "rerun", mutate, args, expect, copy=(RUN,), check=check, **kw
    )


def evalrow(id, mutate, names=None, *args, expect="clear", base="eval", **kw) -> Row:
    return Row(f"eval-{id}", "ovmap-eval", base, mutate, args, expect, names, copy=(RUN,), **kw)


def query(id, argv, names=None, mutate=None, mentions=(), **kw) -> Row:
    return Row(
        f"query-{id}",
        "ovmap-query",
        "none",
        mutate,
        argv,
        "clear",
        names,
        mentions,
        copy=("query",),
        **kw,
    )


SD, FD, RD, BENCH = "{sd}", "{fd}", "{rd}", "{bench}"
MESH = f"{SD}/{{scene}}_vh_clean_2.ply"
SEGS = f"{SD}/{{scene}}_vh_clean_2.0.010000.segs.json"
AGG = f"{SD}/{{scene}}.aggregation.json"
INFO = f"{SD}/{{scene}}.txt"
K_DEPTH = f"{SD}/intrinsic/intrinsic_depth.txt"
K_COLOR = f"{SD}/intrinsic/intrinsic_color.txt"
TSV = "data/scannet/scannetv2-labels.combined.tsv"
POSE0, POSE1 = f"{SD}/pose/0.txt", f"{SD}/pose/1.txt"
DEPTH0, DEPTH2 = f"{SD}/depth/0.png", f"{SD}/depth/2.png"
COLOR0 = f"{SD}/color/0.jpg"
MASK0, SCORE0 = f"{SD}/masks2d/0.png", f"{SD}/masks2d/0.json"
PRED = f"{BENCH}/{{scene}}.txt"
PRED_MASK0 = f"{BENCH}/pred_mask/{{scene}}_000.txt"
GT = f"{BENCH}/gt/{{scene}}.txt"
Q = "data/query"
TAKEN = write("out/taken", "a file where a folder should be\n")
FAILED = (*TRUSTED, "config.yaml")  # a failed first run leaves no config either
GARBAGE = b"this is not what it claims to be\n\x00\x01\x02"

# fmt: off
ROWS: list[Row] = [
    # --- ScanNet layout: dataset root, split, scene --------------------------------------------
    config("root-missing", "dataset.root={data}/nowhere", names="data/nowhere"),
    config("root-is-scans-folder", "dataset.root={data}/scannet/scans", names="data/scannet/scans", mentions=(SCENE,)),
    config("unknown-scene", "dataset.scenes=[scene0000_00]", names="data/scannet", mentions=("scene0000_00",)),
    config("split-file-missing", "dataset.split=val", "dataset.scenes=null", names="data/scannet/scannetv2_val.txt"),
    scannet("split-file-empty", write("data/scannet/scannetv2_val.txt", ""), "data/scannet/scannetv2_val.txt", "dataset.split=val", "dataset.scenes=null"),
    scannet("split-lists-unknown-scene", write("data/scannet/scannetv2_val.txt", "scene0707_00\n"), "data/scannet", "dataset.split=val", "dataset.scenes=null", mentions=("scene0707_00",)),
    scannet("no-scans-folder", rm("data/scannet/scans"), "data/scannet/scans", "dataset.scenes=null"),
    # --- mesh, segs, aggregation, label map ---------------------------------------------------
    scannet("mesh-missing", rm(MESH), MESH),
    scannet("mesh-truncated", truncate(MESH, 0.6), MESH),
    scannet("mesh-not-ply", write(MESH, GARBAGE), MESH),
    scannet("mesh-empty-file", write(MESH, b""), MESH),
    scannet("mesh-without-faces", drop_faces(MESH), MESH),
    scannet("mesh-without-faces-superpoints-none", drop_faces(MESH), MESH, "superpoints=none", expect="skip"),
    scannet("segs-not-json", write(SEGS, "{segIndices: [1, 2"), SEGS),
    scannet("segs-too-short", edit_json(SEGS, lambda d: {**d, "segIndices": d["segIndices"][:100]}), SEGS),
    scannet("segs-missing-with-aggregation", rm(SEGS), SEGS),
    scannet("aggregation-not-json", write(AGG, "{"), AGG),
    scannet("aggregation-without-seggroups", write(AGG, '{"sceneId": "x"}'), AGG),
    scannet("aggregation-objectid-out-of-range", edit_json(AGG, lambda d: {**d, "segGroups": [{**d["segGroups"][0], "objectId": 5000}, *d["segGroups"][1:]]}), AGG),
    scannet("label-map-missing", rm(TSV), TSV),
    scannet("label-map-not-tsv", write(TSV, GARBAGE), TSV),
    # --- SensReader export: folders and frame files --------------------------------------------
    scannet("color-folder-missing", rm(f"{SD}/color"), f"{SD}/color"),
    scannet("depth-folder-missing", rm(f"{SD}/depth"), f"{SD}/depth"),
    scannet("pose-folder-missing", rm(f"{SD}/pose"), f"{SD}/pose"),
    scannet("one-depth-missing", rm(DEPTH2), f"{SD}/depth"),
    scannet("one-pose-missing", rm(f"{SD}/pose/2.txt"), f"{SD}/pose"),
    scannet("extra-pose-without-colour", write(f"{SD}/pose/99.txt", "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"), f"{SD}/pose"),
    scannet("no-frames", steps(*(each(f"{SD}/{sub}/*", rm) for sub in ("color", "depth", "pose"))), SD),
    scannet("depth-png-truncated", truncate(DEPTH2, 0.3), DEPTH2),
    scannet("depth-png-garbage", write(DEPTH2, GARBAGE), DEPTH2),
    scannet("depth-png-rgb", recolor_png(DEPTH0, "RGB"), DEPTH0),
    scannet("depth-png-8bit", recolor_png(DEPTH0, "L"), DEPTH0),
    scannet("colour-jpg-garbage", write(COLOR0, GARBAGE), COLOR0),
    scannet("colour-jpg-empty", write(COLOR0, b""), COLOR0),
    scannet("colour-saved-as-png", each(f"{SD}/color/*.jpg", lambda r: rename(r, Path(r).with_suffix(".png").name)), f"{SD}/color"),
    # --- poses ---------------------------------------------------------------------------------
    scannet("pose-not-numbers", write(POSE1, "identity\n"), POSE1),
    scannet("pose-3x4", edit_text(POSE1, lambda t: "\n".join(t.splitlines()[:3]) + "\n"), POSE1),
    scannet("pose-empty", write(POSE1, ""), POSE1),
    scannet("pose-rotation-scaled", edit_matrix(POSE1, scale_rotation), POSE1),
    scannet("pose-mirrored", edit_matrix(POSE1, mirror), POSE1),
    scannet("pose-last-row", edit_matrix(POSE1, bad_last_row), POSE1),
    scannet("pose-nan", edit_matrix(POSE1, put(float("nan"), 0, 3)), f"{SD}/pose", expect="skip"),
    scannet("pose-inf", edit_matrix(POSE1, put(float("inf"), 1, 1)), f"{SD}/pose", expect="skip"),
    scannet("pose-all-nan", each(f"{SD}/pose/*.txt", lambda r: edit_matrix(r, put(float("nan"), 2, 3))), f"{SD}/pose"),
    # --- intrinsics and image geometry -------------------------------------------------------
    scannet("intrinsics-missing-no-info", steps(rm(K_DEPTH), rm(INFO)), K_DEPTH),
    scannet("intrinsics-not-numbers", write(K_DEPTH, "fx fy cx cy\n"), K_DEPTH),
    scannet("intrinsics-5-numbers", write(K_DEPTH, "1 2 3 4 5\n"), K_DEPTH),
    scannet("intrinsics-nan", edit_matrix(K_DEPTH, put(float("nan"), 0, 2)), K_DEPTH),
    scannet("intrinsics-fx-zero", edit_matrix(K_DEPTH, put(0.0, 0, 0)), K_DEPTH),
    scannet("intrinsics-fy-negative", edit_matrix(K_DEPTH, put(-288.9, 1, 1)), K_DEPTH),
    scannet("intrinsics-fx-inf", edit_matrix(K_DEPTH, put(float("inf"), 0, 0)), K_DEPTH),
    scannet("colour-intrinsics-fx-zero", edit_matrix(K_COLOR, put(0.0, 0, 0)), K_COLOR),
    scannet("intrinsics-for-640x480", steps(edit_matrix(K_DEPTH, scale_intrinsics(2)), rm(INFO)), K_DEPTH),
    scannet("intrinsics-for-1280x960", steps(edit_matrix(K_DEPTH, scale_intrinsics(4)), rm(INFO)), K_DEPTH),
    scannet("depth-size-vs-scene-txt", edit_text(INFO, scene_info(depthWidth=640, depthHeight=480)), DEPTH0, mentions=("640", "480", "320", "240")),
    scannet("colour-size-vs-scene-txt", edit_text(INFO, scene_info(colorWidth=1296, colorHeight=968)), COLOR0, mentions=("1296", "968", "320", "240")),
    scannet("one-depth-frame-other-size", resize_image(DEPTH2, (160, 120)), DEPTH2),
    scannet("one-colour-frame-other-size", resize_image(f"{SD}/color/2.jpg", (160, 120)), f"{SD}/color/2.jpg"),
    # --- precomputed 2D masks ------------------------------------------------------------------
    scannet("masks-folder-missing", rm(f"{SD}/masks2d"), f"{SD}/masks2d"),
    scannet("mask-png-missing", rm(f"{SD}/masks2d/2.png"), f"{SD}/masks2d/2.png"),
    scannet("masks-zero-padded-stems", each(f"{SD}/masks2d/*", lambda r: rename(r, Path(r).name.zfill(10))), MASK0),
    scannet("mask-png-garbage", write(MASK0, GARBAGE), MASK0),
    scannet("mask-png-rgb", recolor_png(MASK0, "RGB"), MASK0),
    scannet("mask-png-other-size", resize_image(MASK0, (160, 120)), MASK0),
    scannet("scores-not-json", write(SCORE0, "scores: 1"), SCORE0),
    scannet("scores-key-missing", write(SCORE0, '{"score": [1.0]}'), SCORE0),
    scannet("scores-too-few", edit_json(SCORE0, scores(lambda s: s[:1])), SCORE0),
    scannet("scores-too-many", edit_json(SCORE0, scores(lambda s: [*s, 0.5, 0.5])), SCORE0),
    scannet("scores-negative", edit_json(SCORE0, scores(lambda s: [-0.5, *s[1:]])), SCORE0),
    scannet("scores-nan", edit_text(SCORE0, lambda t: t.replace("1.0", "NaN", 1)), SCORE0),
    scannet("scores-above-one", edit_json(SCORE0, scores(lambda s: [1.5, *s[1:]])), SCORE0),
    config("masks-root-missing", "segmenter.root={data}/masks", names="data/masks/{scene}/masks2d"),
    # --- valid variations that must run ---------------------------------------------------------
    scannet("scenes-win-over-split", None, None, "dataset.split=val", expect="ok", check=split_ignored),
    scannet("intrinsics-from-scene-txt", rm(f"{SD}/intrinsic"), expect="ok", check=has_metrics),
    scannet("no-scene-txt", rm(INFO), expect="ok", check=has_metrics),
    scannet("no-aggregation", rm(AGG), expect="ok", check=no_scores_written),
    scannet("no-score-json", each(f"{SD}/masks2d/*.json", rm), expect="ok", check=has_metrics),
    # --- config values --------------------------------------------------------------------------
    config("merge-threshold-2", "merge.threshold=2", mentions=("threshold", "2")),
    config("merge-threshold-0", "merge.threshold=0", mentions=("threshold",)),
    config("frame-stride-0", "dataset.frame_stride=0", mentions=("frame_stride", "0")),
    config("max-frames-0", "dataset.max_frames=0", mentions=("max_frames",)),
    config("depth-scale-0", "dataset.depth_scale=0", mentions=("depth_scale",)),
    config("depth-scale-negative", "dataset.depth_scale=-1000", mentions=("depth_scale", "-1000")),
    config("split-typo", "dataset.split=vall", "dataset.scenes=null", mentions=("vall",)),
    config("shard-out-of-range", "shard=2", "num_shards=2", mentions=("shard",)),
    config("num-shards-0", "num_shards=0", mentions=("num_shards",)),
    config("min-score-nan", "segmenter.min_score=nan", mentions=("min_score",)),
    config("mask-folder-absolute", "segmenter.folder=/masks2d", mentions=("folder", "/masks2d")),
    config("border-frac-too-big", "segmenter.border_frac=0.9", mentions=("border_frac",)),
    config("device-unknown", "device=tpu", mentions=("device", "tpu")),
    config("eval-benchmark-unknown", "eval.benchmark=scannet201", mentions=("scannet201",)),
    config("key-typo", "merge.threshhold=0.5", mentions=("threshhold",)),
    config("group-option-typo", "dataset=scanet", mentions=("scanet",)),
    config("wrong-type", "dataset.frame_stride=ten", mentions=("frame_stride", "ten")),
    config("synthetic-preset-unknown", "dataset.preset=huge", base="synthetic", copy=(), mentions=("huge",)),
    config("run-dir-is-a-file", "hydra.run.dir={out}/taken", names="out/taken", mutate=TAKEN),
    config("benchmark-dir-is-a-file", "benchmark_dir={out}/taken", names="out/taken", mutate=TAKEN),
    config("cache-dir-is-a-file", "cache_dir={out}/taken", base="synthetic", copy=(), names="out/taken", mutate=TAKEN),
    config("top-level-key-typo", "+export_benchmarks=true", mentions=("'export_benchmarks'", "did you mean export_benchmark?")),
    config("depth-scale-nan", "dataset.depth_scale=nan", mentions=("dataset.depth_scale", "nan")),
    # --- a failed run, then the fixed rerun into the same folder ----------------------------------
    config("device-cuda-without-gpu", "device=cuda", mentions=("device=cuda",), no_gpu=True, check=fixed_rerun("scannet", "device=cpu"), absent=FAILED),
    folder("depth-scale-nan-then-fixed", None, None, "dataset.depth_scale=nan", mentions=("dataset.depth_scale", "nan"), check=fixed_rerun("folder", "dataset.depth_scale=1000"), absent=FAILED),
    folder("scene-name-with-space-then-fixed", copy_scene_as(FD, "tiny scene"), None, "dataset.scenes=['tiny scene']", mentions=("tiny scene", "space"), check=fixed_rerun("folder"), absent=FAILED),
    scannet("depth-png-garbage-then-fixed", write(DEPTH2, GARBAGE), DEPTH2, check=fixed_rerun("scannet", restore=DEPTH2), absent=FAILED),
    scannet("mesh-nan-vertex", nan_vertex(MESH), MESH, mentions=("NaN", "vertex 5")),
    scannet("depth-all-zero", each(f"{SD}/depth/*.png", zero_depth), f"{SD}/depth", mentions=("all zero",)),
    folder("depth-all-zero", each(f"{FD}/depth/*.png", zero_depth), f"{FD}/depth", mentions=("all zero",)),
    # --- run folders: reruns ----------------------------------------------------------------------
    rerun("complete-outputs-skip", None, check=was_skipped),
    rerun("force-recomputes", None, "force=true"),
    rerun("deleted-pred-mask", rm(PRED_MASK0)),
    rerun("truncated-pred-mask", truncate(PRED_MASK0, 0.5)),
    rerun("deleted-prediction-list", rm(PRED)),
    rerun("truncated-map", truncate(f"{RUN}/maps/{{scene}}.npz", 0.5)),
    rerun("another-config", None, OTHER_CONFIG, expect="clear", names=RUN, mentions=("force=true",), check=force_replaces, absent=()),
    rerun("tampered-manifest-absolute", list_in_manifest(lambda c: str(c.path(PRECIOUS))), OTHER_CONFIG, "force=true", expect="clear", names=f"{RUN}/manifests/{{scene}}.json", mentions=("nothing of scene",), check=precious_survives, absent=(), category="refused"),
    rerun("tampered-manifest-dotdot", list_in_manifest("../out/precious.txt"), "force=true", expect="clear", names=f"{RUN}/manifests/{{scene}}.json", mentions=("../out/precious.txt",), check=precious_survives, absent=(), category="refused"),
    Row("rerun-copy-sharing-benchmark-dir", "ovmap", "scannet", copy_of_a_run_sharing_its_benchmark_dir, ("benchmark_dir={out}/bench", OTHER_CONFIG, "force=true"), "clear", SHARED_BENCH, ("<tmp>/original", f"<tmp>/{RUN}"), copy=("scannet",), check=original_survives, absent=(), category="refused"),
    Row("rerun-failed-leaves-no-metrics", "ovmap", "scannet", steps(prior_run(), rm(MASK0)), ("force=true",), "clear", MASK0, copy=("scannet",), absent=("metrics.json",)),
    # --- own RGB-D folder (dataset=folder) -------------------------------------------------------
    config("folder-root-missing", "dataset.root={data}/nowhere", names="data/nowhere", base="folder", copy=()),
    Row("folder-unknown-scene", "ovmap", "folder", None, ("dataset.scenes=[kitchen]",), "clear", "data/folder/kitchen", copy=("folder",)),
    folder("intrinsics-missing", rm(f"{FD}/intrinsics.json"), FD),
    folder("intrinsics-not-json", write(f"{FD}/intrinsics.json", "{K: 1"), f"{FD}/intrinsics.json"),
    folder("intrinsics-keys", write(f"{FD}/intrinsics.json", '{"f": 500}'), f"{FD}/intrinsics.json"),
    folder("intrinsics-txt-4-numbers", steps(rm(f"{FD}/intrinsics.json"), write(f"{FD}/intrinsics.txt", "500 500 160 120\n")), f"{FD}/intrinsics.txt"),
    folder("intrinsics-fx-zero", edit_json(f"{FD}/intrinsics.json", lambda d: {"K": [[0.0, 0, 159.5], [0, 288.9, 119.5], [0, 0, 1]]}), f"{FD}/intrinsics.json"),
    folder("intrinsics-nan", write(f"{FD}/intrinsics.json", '{"fx": NaN, "fy": 288.9, "cx": 159.5, "cy": 119.5}'), f"{FD}/intrinsics.json"),
    folder("pose-missing", rm(f"{FD}/poses/000002.txt"), f"{FD}/poses/000002.txt"),
    folder("depth-missing", rm(f"{FD}/depth/000002.png"), f"{FD}/depth/000002.png"),
    folder("pose-12-numbers", edit_text(f"{FD}/poses/000001.txt", lambda t: "\n".join(t.splitlines()[:3]) + "\n"), f"{FD}/poses/000001.txt"),
    folder("pose-last-row", edit_matrix(f"{FD}/poses/000001.txt", bad_last_row), f"{FD}/poses/000001.txt"),
    folder("pose-nan", edit_matrix(f"{FD}/poses/000001.txt", put(float("nan"), 0, 3)), f"{FD}/poses/000001.txt"),
    folder("pose-mirrored", edit_matrix(f"{FD}/poses/000001.txt", mirror), f"{FD}/poses/000001.txt"),
    folder("depth-png-rgb", recolor_png(f"{FD}/depth/000000.png", "RGB"), f"{FD}/depth/000000.png"),
    folder("one-depth-frame-other-size", resize_image(f"{FD}/depth/000002.png", (160, 120)), f"{FD}/depth/000002.png"),
    folder("one-colour-frame-other-size", resize_image(f"{FD}/color/000002.png", (160, 120)), f"{FD}/color/000002.png"),
    folder("mesh-garbage", write(f"{FD}/mesh.ply", GARBAGE), f"{FD}/mesh.ply"),
    folder("no-colour-images", each(f"{FD}/color/*", rm), f"{FD}/color"),
    folder("masks-missing", rm(f"{FD}/masks2d"), f"{FD}/masks2d"),
    folder("depth-scale-0", None, None, "dataset.depth_scale=0", mentions=("depth_scale",)),
    folder("intrinsics-txt", steps(rm(f"{FD}/intrinsics.json"), write(f"{FD}/intrinsics.txt", "288.935 0 159.5\n0 288.935 119.5\n0 0 1\n")), expect="ok", check=no_scores_written),
    # --- Replica (dataset=replica) -----------------------------------------------------------------
    config("replica-root-missing", "dataset.root={data}/nowhere", names="data/nowhere", base="replica", copy=()),
    replica("scene-missing", None, "data/replica/office9", "dataset.scenes=[office9]"),
    replica("results-missing", rm(f"{RD}/results"), f"{RD}/results"),
    replica("traj-missing", rm(f"{RD}/traj.txt"), f"{RD}/traj.txt"),
    replica("traj-short", edit_text(f"{RD}/traj.txt", lambda t: "\n".join(t.splitlines()[:2]) + "\n"), f"{RD}/traj.txt"),
    replica("traj-bad-line", edit_text(f"{RD}/traj.txt", lambda t: t.replace(" ", " x ", 1)), f"{RD}/traj.txt"),
    replica("mesh-missing", rm("data/replica/{scene}_mesh.ply"), "data/replica/{scene}_mesh.ply"),
    replica("mesh-truncated", truncate("data/replica/{scene}_mesh.ply", 0.5), "data/replica/{scene}_mesh.ply"),
    replica("depth-missing", rm(f"{RD}/results/depth000002.png"), f"{RD}/results/depth000002.png"),
    replica("size-not-configured", None, f"{RD}/results/frame000000.jpg", "dataset.width=1200", "dataset.height=680"),
    replica("gt-wrong-length", edit_text("data/replica/ground_truth/{scene}.txt", lambda t: "\n".join(t.splitlines()[:50]) + "\n"), "data/replica/ground_truth/{scene}.txt"),
    replica("gt-dir-without-file", None, "out/{scene}.txt", "dataset.gt_dir={out}"),
    replica("masks-missing", rm(f"{RD}/masks2d"), f"{RD}/masks2d"),
    # --- ovmap-eval ---------------------------------------------------------------------------
    evalrow("pred-dir-missing", None, "out/nowhere", "--pred-dir={out}/nowhere"),
    evalrow("gt-dir-missing", None, "out/nowhere", "--gt-dir={out}/nowhere"),
    evalrow("gt-dir-empty", None, "out", "--gt-dir={out}"),
    evalrow("gt-not-integers", write(GT, "1\n2\nthree\n"), GT),
    evalrow("gt-empty", write(GT, ""), GT),
    evalrow("pred-line-two-fields", edit_text(PRED, prediction_line(lambda ln: " ".join(ln.split()[:2]))), PRED),
    evalrow("pred-score-nan", edit_text(PRED, prediction_line(lambda ln: " ".join([*ln.split()[:2], "nan"]))), PRED),
    evalrow("pred-label-not-integer", edit_text(PRED, prediction_line(lambda ln: " ".join([ln.split()[0], "chair", ln.split()[2]]))), PRED),
    evalrow("pred-list-binary", write(PRED, b"\xff\xfe\x00\x81"), PRED),
    evalrow("pred-mask-missing", rm(PRED_MASK0), PRED),
    evalrow("pred-mask-short", truncate(PRED_MASK0, 0.5), PRED_MASK0),
    evalrow("pred-mask-absolute", mask_path(lambda c: str(c.run / "x.txt")), PRED),
    evalrow("pred-mask-escapes", mask_path("../x.txt"), PRED),
    evalrow("pred-mask-etc-passwd", mask_path("../../../../etc/passwd"), PRED),
    evalrow("pred-mask-reaches-etc-passwd", mask_path(passwd_from_bench), PRED),
    evalrow("pred-mask-symlink-outside", move_out_and_link(PRED_MASK0, f"{RUN}/x.txt"), PRED),
    evalrow("gt-symlink-outside", move_out_and_link(GT, "out/gt-elsewhere.txt"), GT),
    evalrow("out-under-a-file", TAKEN, "out/taken", "--out={out}/taken/eval.json"),
    evalrow("benchmark-unknown", None, None, "--benchmark=scannet201", mentions=("scannet201",)),
    evalrow("gt-without-prediction", rm(PRED), BENCH, expect="skip"),
    evalrow("prediction-without-gt", write(f"{BENCH}/scene0999_00.txt", ""), f"{BENCH}/gt", expect="skip"),
    # --- ovmap-query -----------------------------------------------------------------------------
    query("map-missing", ("{data}/query/none.npz", "a chair"), f"{Q}/none.npz"),
    query("map-garbage", ("{data}/query/clip.npz", "a chair"), f"{Q}/clip.npz", write(f"{Q}/clip.npz", GARBAGE)),
    query("map-truncated", ("{data}/query/clip.npz", "a chair"), f"{Q}/clip.npz", truncate(f"{Q}/clip.npz", 0.5)),
    query("map-not-ovmap", ("{data}/query/other.npz", "a chair"), f"{Q}/other.npz", lambda c: np.savez(c.path(f"{Q}/other.npz"), x=np.zeros(3))),
    query("map-without-features", ("{data}/query/plain.npz", "a chair"), f"{Q}/plain.npz"),
    query("top-k-0", ("{data}/query/clip.npz", "a chair", "--top-k", "0"), mentions=("--top-k",)),
    query("top-k-not-a-number", ("{data}/query/clip.npz", "a chair", "--top-k", "five"), mentions=("--top-k", "five")),
    query("empty-text", ("{data}/query/clip.npz", ""), mentions=("text",)),
    query("out-under-a-file", ("{data}/query/clip.npz", "a chair", "--out", "{out}/taken/answer.png"), "out/taken", TAKEN),
]
# fmt: on
ROWS_BY_ID = {r.id: r for r in ROWS}
assert len(ROWS_BY_ID) == len(ROWS), "duplicate row ids"


# --------------------------------------------------------------------------------------------
# the one test per row


def _error_text(res: Result, tool: str) -> str | None:
    """stderr from the first ``<tool>: error: `` line on, or None when there is none."""
    lines = res.err.splitlines()
    for i, line in enumerate(lines):
        if line.startswith(f"{tool}: error: "):
            return "\n".join(lines[i:])
    return None


def run_row(row: Row, case: Case) -> Result:
    for what in row.copy:
        case.copy(what)
    if row.mutate is not None:
        row.mutate(case)
    if row.tool == "ovmap-eval" and row.base == "eval":
        args = case.base_args("eval")
        for extra in row.args:  # --flag=value replaces the base's --flag
            flag = extra.split("=", 1)[0]
            i = args.index(flag)
            args[i + 1] = case.fmt(extra.split("=", 1)[1])
    elif row.tool == "ovmap-query":
        args = [case.fmt(a) for a in row.args]
        if "--out" not in args:
            args += ["--out", str(case.out / "answer.png")]
    else:
        args = merge_args(case.base_args(row.base), [case.fmt(a) for a in row.args])
    return case.tool(row.tool, args)


def check_row(row: Row, case: Case, res: Result) -> str:
    """Asserts the row's expectation; returns its category for the matrix's counts."""
    where = f"row {row.id} ({row.expect})"
    tail = res.tail()
    expect("Traceback" not in res.err, f"{where}: a traceback\n{tail}")
    expect("Error executing job" not in res.err, f"{where}: Hydra's wrapped error\n{tail}")
    expect("UserWarning" not in res.err, f"{where}: a raw python warning, not a log line\n{tail}")
    if row.expect == "clear":
        expect(res.code == 2, f"{where}: exit {res.code}, expected 2\n{tail}")
        message = _error_text(res, row.tool)
        expect(message is not None, f"{where}: no '{row.tool}: error: ' line\n{tail}")
        if row.names is not None:
            name = Path(case.fmt(row.names)).name
            expect(name in message, f"{where}: the message does not name {name}\n{tail}")
        shown = message.replace(str(case.tmp), "<tmp>")
        for m in row.mentions:
            expect(case.fmt(m) in shown, f"{where}: the message does not mention {m!r}\n{tail}")
        if row.tool == "ovmap":
            for pattern in row.absent:
                left = sorted(case.run.glob(case.fmt(pattern)))
                expect(not left, f"{where}: a failed run left {left}\n{tail}")
        elif row.tool == "ovmap-eval":
            expect(not (case.out / "eval.json").exists(), f"{where}: --out JSON written\n{tail}")
        else:
            pngs = sorted(case.tmp.rglob("*.png"))
            expect(not pngs, f"{where}: a PNG was written: {pngs}\n{tail}")
    elif row.expect == "skip":
        expect(res.code == 0, f"{where}: exit {res.code}, expected 0\n{tail}")
        name = Path(case.fmt(row.names)).name
        warned = [ln for ln in res.err.splitlines() if name in ln and "warning" in ln.lower()]
        expect(warned, f"{where}: no warning line on stderr naming {name}\n{tail}")
    else:
        expect(res.code == 0, f"{where}: exit {res.code}, expected 0\n{tail}")
    if row.check is not None:
        try:
            row.check(case, res)
        except pytest.fail.Exception as exc:
            pytest.fail(f"{where}: {exc.msg}\n{tail}", pytrace=False)
    return row.category or {"clear": "clear", "skip": "skip", "ok": "other"}[row.expect]


@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_bad_input(row, world, tmp_path, capfd, monkeypatch, bad_input_matrix):
    bad_input_matrix.attempted(row.id)
    case = Case(tmp_path, world, InProcess(capfd, FixedEncoder()))
    if row.no_gpu:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    res = run_row(row, case)
    bad_input_matrix.passed(row.id, check_row(row, case, res))


# The in-process runner stands for the console scripts: a few rows through the real ones.
SCRIPT_ROWS = [
    "config-unknown-scene",
    "config-merge-threshold-2",
    "scannet-pose-nan",
    "scannet-depth-png-garbage",
    "scannet-mask-png-missing",
    "eval-pred-mask-missing",
]


@pytest.mark.slow
@pytest.mark.parametrize("row_id", SCRIPT_ROWS)
def test_console_script_agrees(row_id, world, tmp_path, scripts):
    row = ROWS_BY_ID[row_id]
    case = Case(tmp_path, world, Scripts(scripts))
    check_row(row, case, run_row(row, case))
