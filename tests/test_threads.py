"""The thread policy (ovmap.utils.threads) and the benchmarks' CPU load (ovmap.testing.load)."""

import json
import os
import subprocess
import sys
import textwrap
import time

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.testing.load import busy_load
from ovmap.utils.threads import (
    LIVE_THREADS,
    check_threads,
    launcher_jobs,
    read_ahead_workers,
    resolve_threads,
    threads_arg,
)

register_configs()


def _compose(name, *overrides, hydra=False):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(name, list(overrides), return_hydra_config=hydra)


# ----- resolution ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("value", "job", "cores", "n_jobs", "total", "compute", "read_ahead"),
    [
        ("auto", "live", 2, 1, LIVE_THREADS, 1, 0),
        ("auto", "live", 64, 4, LIVE_THREADS, 1, 0),  # live: never the cores, never divided
        ("auto", "ovmap", 1, 1, 1, 1, 0),  # one core: frames read in the calling thread
        ("auto", "ovmap", 2, 1, 2, 1, 1),  # one reader beside one compute thread
        ("auto", "ovmap", 8, 1, 8, 6, 2),  # readers capped at READ_AHEAD_WORKERS
        ("auto", "ovmap", 8, 3, 2, 1, 1),  # 8 // 3 each under the joblib launcher
        ("auto", "ovmap", 8, 4, 2, 1, 1),
        ("auto", "ovmap", 8, 16, 1, 1, 0),  # more jobs than cores: one thread each
        (3, "ovmap", 8, 4, 3, 1, 2),  # a number is the job's own, not divided
        (3, "live", 2, 1, 3, 3, 0),  # a live run reads no frames ahead
    ],
)
def test_resolution_per_job_kind(value, job, cores, n_jobs, total, compute, read_ahead):
    b = resolve_threads(value, job, cores=cores, n_jobs=n_jobs)
    assert (b.total, b.compute, b.read_ahead) == (total, compute, read_ahead)
    assert b.compute + b.read_ahead == max(total, 1) and b.cores == cores and b.n_jobs == n_jobs


@pytest.mark.parametrize("bad", [0, -2, "four", "", 2.5, True, None, [2]])
def test_bad_values_name_the_key_and_the_value(bad):
    with pytest.raises(InputError, match=r"threads must be auto or a positive integer; got") as e:
        resolve_threads(bad, "ovmap", cores=2, n_jobs=1)
    assert repr(bad) in str(e.value)
    with pytest.raises(InputError, match="job must be one of"):
        resolve_threads("auto", "offline", cores=2, n_jobs=1)
    assert check_threads(1) == 1


def test_benchmark_flag_parses_as_the_config_does():
    import argparse

    assert threads_arg("auto") == "auto" and threads_arg(" 4 ") == 4
    for bad in ("0", "-1", "many"):
        with pytest.raises(argparse.ArgumentTypeError, match="--threads must be auto"):
            threads_arg(bad)


@pytest.fixture
def hydra_config():
    """Sets HydraConfig as a job of a multirun would see it; unset after."""

    def set_to(*overrides):
        HydraConfig.instance().set_config(_compose("config", *overrides, hydra=True))

    yield set_to
    HydraConfig.instance().cfg = None


def test_launcher_jobs_from_hydra(hydra_config):
    assert launcher_jobs(cores=8) == 1  # no Hydra
    hydra_config("hydra/launcher=joblib", "hydra.launcher.n_jobs=3", "hydra.mode=MULTIRUN")
    assert launcher_jobs(cores=8) == 3
    assert resolve_threads("auto", "ovmap", cores=8).total == 2
    assert resolve_threads("auto", "live", cores=8).total == LIVE_THREADS
    hydra_config("hydra/launcher=joblib", "hydra.launcher.n_jobs=-1", "hydra.mode=MULTIRUN")
    assert launcher_jobs(cores=8) == 8  # joblib's -1: every core
    hydra_config("hydra/launcher=joblib", "hydra.launcher.n_jobs=-3", "hydra.mode=MULTIRUN")
    assert launcher_jobs(cores=8) == 6
    hydra_config("hydra/launcher=joblib", "hydra.launcher.n_jobs=3")  # a single run
    assert launcher_jobs(cores=8) == 1
    hydra_config("hydra.mode=MULTIRUN")  # the basic launcher: one job after another
    assert launcher_jobs(cores=8) == 1


# ----- the config ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["config", "live"])
def test_both_configs_have_threads_auto_and_refuse_bad_values(name):
    cfg = _compose(name)
    assert cfg.threads == "auto"
    assert _compose(name, "threads=3").threads == 3
    job = "live" if name == "live" else "ovmap"
    with pytest.raises(InputError, match="threads must be auto or a positive integer; got 0"):
        resolve_threads(_compose(name, "threads=0").threads, job)


def test_threads_do_not_change_the_config_key():
    from ovmap.run_folder import config_key

    base = config_key(_compose("config"))
    assert config_key(_compose("config", "threads=1")) == base
    assert config_key(_compose("config", "seed=1")) != base


def test_jobs_refuse_bad_threads_before_writing(tmp_path):
    from ovmap.live.cli import run_live
    from ovmap.run import run

    with pytest.raises(InputError, match="threads must be auto or a positive integer; got 0"):
        run(_compose("config", "dataset.preset=tiny", "threads=0"), tmp_path / "a")
    with pytest.raises(InputError, match="got 'many'"):
        run_live(_compose("live", "dataset.preset=tiny", "threads=many"), tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ----- applying it -----------------------------------------------------------------------------
def _fresh_process(code: str) -> dict:
    """Runs ``code`` in a fresh Python with the libraries' default pools (every core, as a
    user's run has them); the JSON its last line prints."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


_APPLY = """
    import importlib.util, json, logging, numba, torch
    from ovmap.pipeline import READ_AHEAD_WORKERS
    from ovmap.utils.threads import apply_threads, read_ahead_workers, resolve_threads

    got = []
    h = logging.Handler(); h.emit = lambda r: got.append(r.getMessage())
    logging.getLogger("ovmap").addHandler(h)

    def now(applied):
        return [torch.get_num_threads(), torch.get_num_interop_threads(), numba.get_num_threads(),
                read_ahead_workers(READ_AHEAD_WORKERS), list(applied[1:])]

    seen = {"default_read_ahead": read_ahead_workers(READ_AHEAD_WORKERS)}
    seen["live"] = now(apply_threads(resolve_threads("auto", "live", cores=2)))
    torch.ones(1000, 1000).sum()  # work after the pools were sized
    seen["ovmap"] = now(apply_threads(resolve_threads(4, "ovmap", cores=2)))
    seen["again"] = now(apply_threads(resolve_threads(3, "live", cores=2)))
    seen["warnings"] = got
    seen["numba_max"] = numba.config.NUMBA_NUM_THREADS
    seen["open3d"] = importlib.util.find_spec("open3d") is not None
    print(json.dumps(seen))
"""


def test_apply_sets_torch_and_numba_and_the_read_ahead():
    """From the libraries' defaults down to one thread (numba's pool starting must not put
    torch's back up), then up again: intra-op, numba and the read-ahead follow; torch's
    inter-op pool keeps its first size, warned about once."""
    seen = _fresh_process(_APPLY)
    assert seen["default_read_ahead"] == 2  # no policy applied: READ_AHEAD_WORKERS
    tbb = (lambda n: n) if seen["open3d"] else (lambda n: None)
    assert seen["live"] == [1, 1, 1, 0, [1, 1, 1, tbb(1)]]
    two, three = min(2, seen["numba_max"]), min(3, seen["numba_max"])
    assert seen["ovmap"] == [2, 1, two, 2, [2, 1, two, tbb(2)]]  # 4 = 2 compute + 2 readers
    assert seen["again"] == [3, 1, three, 0, [3, 1, three, tbb(3)]]
    assert len(seen["warnings"]) == 1 and "inter-op pool keeps 1" in seen["warnings"][0]


def test_open3d_starts_no_tbb_worker_under_one_thread():
    """open3d's tensor ops run on its TBB pool (the live mesh's fusion among them): with one
    thread applied they run in the calling thread alone."""
    pytest.importorskip("open3d")
    seen = _fresh_process(
        """
        import json, os
        from ovmap.utils.threads import thread_policy
        cap = thread_policy(1, "live")["tbb"]
        import open3d as o3d
        before = len(os.listdir("/proc/self/task"))
        a = o3d.core.Tensor.ones((4_000_000,), o3d.core.float32)
        for _ in range(5):
            a = (a + a) * a
        print(json.dumps([cap, before, len(os.listdir("/proc/self/task"))]))
        """
    )
    assert seen[0] == 1 and seen[2] == seen[1]


def test_read_ahead_follows_the_applied_policy():
    from ovmap.utils.threads import apply_threads

    assert read_ahead_workers(2) in (0, 1, 2)
    apply_threads(resolve_threads(1, "ovmap", cores=4))
    assert read_ahead_workers(2) == 0
    apply_threads(resolve_threads(4, "ovmap", cores=4))
    assert read_ahead_workers(2) == 2  # the conftest fixture puts the process back after


# ----- the benchmarks' load --------------------------------------------------------------------
def _alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie, exited but not reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


def _wait_until_gone(pids: list[int], seconds: float = 20) -> bool:
    end = time.monotonic() + seconds
    while any(_alive(p) for p in pids) and time.monotonic() < end:
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


def test_busy_load_starts_n_processes_and_leaves_none():
    with busy_load(2, max_seconds=60) as load:
        pids = list(load["pids"])
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        time.sleep(0.5)
    assert not any(_alive(p) for p in pids)
    assert load["processes"] == 2 and len(load["loadavg_before"]) == 3
    assert len(load["loadavg_after"]) == 3 and len(load["cpu_seconds"]) == 2
    assert all(c is None or c > 0 for c in load["cpu_seconds"])  # they did spin


def test_busy_load_is_stopped_when_the_block_raises():
    with pytest.raises(RuntimeError, match="boom"), busy_load(1, max_seconds=60) as load:
        pid = load["pids"][0]
        raise RuntimeError("boom")
    assert not _alive(pid)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads process states in /proc")
def test_busy_processes_end_at_their_deadline_and_with_their_parent():
    with busy_load(1, max_seconds=0.5) as load:
        assert _wait_until_gone(load["pids"]), "a busy process outlived its deadline"
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time; from ovmap.testing.load import busy_load\n"
            "with busy_load(2, max_seconds=120) as load:\n"
            "    print(*load['pids'], flush=True); time.sleep(120)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    with parent:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        parent.kill()  # SIGKILL: no finally runs, the spinners must notice by themselves
    assert _wait_until_gone(pids), "a busy process outlived its parent"


def test_busy_load_refuses_bad_counts():
    with pytest.raises(InputError, match="processes >= 0"), busy_load(-1):
        pass


@pytest.mark.slow
def test_joblib_multirun_shares_the_cores_among_its_jobs(tmp_path, scripts):
    scripts.run(
        "ovmap",
        "--multirun",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        "seed=0,1",
        "dataset.preset=tiny",
        "+dataset.preset_overrides.frames=4",
        "pictures=false",
        "save_maps=false",
        f"hydra.sweep.dir={tmp_path}",
        timeout=600,
    )
    runs = sorted(tmp_path.glob("*/metrics.json"))
    assert len(runs) == 2
    cores = len(os.sched_getaffinity(0))
    for path in runs:
        threads = json.loads(path.read_text())["threads"]
        assert threads["n_jobs"] == 2 and threads["total"] == max(1, cores // 2)
        assert threads["torch_intra_op"] == threads["compute"] >= 1
