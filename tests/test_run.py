"""The main job end to end on the tiny synthetic scene, as a user runs it."""

import errno
import io
import json
import logging
import os
import pathlib

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from eval.io import write_ids_txt
from ovmap.config import CONF_DIR
from ovmap.map import InstanceMap
from ovmap.run import run
from ovmap.synthetic import make_synthetic_scene


@pytest.mark.slow
def test_ovmap_console_script_writes_run_folder(tmp_path, scripts):
    out = tmp_path / "run"
    proc = scripts.run(
        "ovmap",
        "dataset.preset=tiny",
        f"hydra.run.dir={out}",
        "export_benchmark=true",
        "export_ply=true",
        timeout=300,
    )
    assert "AP50" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["benchmark"] == "class_agnostic" and metrics["num_scenes"] == 1
    assert 0.0 <= metrics["ap25"] <= 1.0 and 0.0 < metrics["ap50"] <= 1.0
    assert (out / "config.yaml").is_file() and (out / ".hydra" / "config.yaml").is_file()
    imap = InstanceMap.load(out / "maps" / "synthetic_tiny_s0.npz")
    assert imap.num_instances > 0 and imap.config["dataset"]["preset"] == "tiny"
    # the job's defaults end to end: the reconstructed mesh, view-consistent mask errors
    assert imap.config["dataset"]["mesh"] == "reconstructed"
    assert imap.config["segmenter"]["errors"] == "consistent"
    assert (out / "pictures" / "synthetic_tiny_s0.png").stat().st_size > 1000
    assert (out / "ply" / "synthetic_tiny_s0.ply").stat().st_size > 1000
    # The exported ScanNet benchmark files score the same with ovmap-eval.
    scene = make_synthetic_scene("tiny", seed=0, mesh="reconstructed")  # the job's default
    write_ids_txt(tmp_path / "gt" / "synthetic_tiny_s0.txt", scene.gt.instance_ids.numpy())
    again = scripts.eval_class_agnostic(out / "benchmark", tmp_path / "gt", tmp_path / "m.json")
    assert again["ap"] == pytest.approx(metrics["ap"]) and again["ap25"] == pytest.approx(
        metrics["ap25"]
    )


@pytest.mark.slow
def test_bad_override_is_a_clear_error(tmp_path, scripts):
    proc = scripts.run("ovmap", "dataset.preset=huge", f"hydra.run.dir={tmp_path}", ok=False)
    assert proc.returncode != 0
    assert "huge" in proc.stderr and "tiny" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_run_is_deterministic_and_perfect_masks_beat_noisy(tmp_path):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        noisy = compose("config", ["dataset.preset=tiny", "pictures=false"])
        clean = compose("config", ["dataset.preset=tiny", "pictures=false", "segmenter.noise=0"])
    ap_a = run(noisy, tmp_path / "a")
    ap_b = run(noisy, tmp_path / "b")
    assert ap_a == ap_b
    a = InstanceMap.load(tmp_path / "a" / "maps" / "synthetic_tiny_s0.npz")
    b = InstanceMap.load(tmp_path / "b" / "maps" / "synthetic_tiny_s0.npz")
    assert np.array_equal(a.point_instance.numpy(), b.point_instance.numpy())
    run(clean, tmp_path / "c")
    m_noisy = json.loads((tmp_path / "a" / "metrics.json").read_text())
    m_clean = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert m_clean["ap25"] >= m_noisy["ap25"]


@pytest.mark.slow
def test_depth_ablation_sweep_runs_as_hydra_multirun(tmp_path, scripts):
    scripts.run(
        "ovmap",
        "experiment=ovmap_paper",
        "sweep=depth_ablation",
        "dataset.preset=tiny",
        "pictures=false",
        "save_maps=false",
        f"hydra.sweep.dir={tmp_path}",
    )
    runs = sorted(tmp_path.glob("*/metrics.json"))
    assert len(runs) == 3
    modes = {yaml.safe_load((p.parent / "config.yaml").read_text())["depth"]["mode"] for p in runs}
    assert modes == {"raw", "synthetic", "supplemented"}


@pytest.mark.slow
def test_resume_skips_complete_scenes_and_refuses_another_config(tmp_path, caplog):
    import logging

    from ovmap.errors import InputError

    def cfg(*extra):
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose("config", ["dataset.preset=tiny", "pictures=false", *extra])

    out = tmp_path / "run"
    ap = run(cfg(), out)
    with caplog.at_level(logging.INFO, logger="ovmap"):
        assert run(cfg(), out) == ap
    assert "outputs complete, skipped" in caplog.text
    caplog.clear()
    with pytest.raises(InputError, match=r"another config \(merge\.threshold: 0\.3 → 0\.5") as exc:
        run(cfg("merge.threshold=0.5"), out)
    assert str(out) in str(exc.value) and "force=true" in str(exc.value)
    assert (out / "metrics.json").is_file()  # the refused run touched nothing
    with caplog.at_level(logging.INFO):
        run(cfg("merge.threshold=0.5", "force=true"), out)
        run(cfg("force=true"), out)
    assert "skipped" not in caplog.text


def test_shards_partition_the_split():
    from ovmap.errors import InputError
    from ovmap.job import shard_scenes

    names = [f"s{i}" for i in range(7)]
    parts = [shard_scenes(names, i, 3) for i in range(3)]
    assert sorted(n for part in parts for n in part) == names
    with pytest.raises(InputError, match="shard must be in"):
        shard_scenes(names, 3, 3)


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_split_as_multirun_shards_scores_like_one_run(tmp_path, launcher, scripts):
    """Two scenes run as two launcher jobs into one benchmark folder; ovmap-eval over it gives
    the same table as one job mapping both scenes."""
    common = [
        "dataset.preset=tiny",
        "dataset.seeds=[0,1]",
        "pictures=false",
        "export_benchmark=true",
    ]
    bench = tmp_path / "bench"
    scripts.run(
        "ovmap",
        "-m",
        f"hydra/launcher={launcher}",
        *common,
        "num_shards=2",
        "shard=0,1",
        f"benchmark_dir={bench}",
        f"hydra.sweep.dir={tmp_path / 'multi'}",
        timeout=900,
    )
    assert sorted(p.name for p in bench.glob("*.txt")) == [
        "synthetic_tiny_s0.txt",
        "synthetic_tiny_s1.txt",
    ]
    single = tmp_path / "single"
    scripts.run("ovmap", *common, f"hydra.run.dir={single}")
    split = scripts.eval_class_agnostic(bench, bench / "gt", tmp_path / "split.json")
    whole = json.loads((single / "metrics.json").read_text())
    assert split["num_scenes"] == whole["num_scenes"] == 2
    assert split["ap"] == pytest.approx(whole["ap"]) and split["ap50"] == pytest.approx(
        whole["ap50"]
    )


# --- disk and permission failures: one line naming the file, exit 2 --------------------------


def _main(monkeypatch, capfd, *args) -> tuple[int, str]:
    """``ovmap args`` in this process: its exit code and stderr (Hydra's log handlers, which it
    replaces on each run, are put back afterwards)."""
    import sys

    import ovmap.run
    from ovmap.testing import root_log_handlers_kept

    monkeypatch.setattr(sys, "argv", ["ovmap", "dataset.preset=tiny", "pictures=false", *args])
    capfd.readouterr()
    with root_log_handlers_kept():
        try:
            ovmap.run.main()
            code = 0
        except SystemExit as exc:
            code = exc.code
    return code, capfd.readouterr().err


def _denied(self):
    raise PermissionError(errno.EACCES, "Permission denied", self.baseFilename)


def test_a_run_folder_hydra_cannot_write_is_a_clear_error(tmp_path, monkeypatch, capfd):
    """The log file is the first thing Hydra writes there (simulated: root writes anywhere)."""
    monkeypatch.setattr(logging.FileHandler, "_open", _denied)
    code, err = _main(monkeypatch, capfd, f"hydra.run.dir={tmp_path / 'run'}")
    assert code == 2 and "Traceback" not in err
    assert f"ovmap: error: {tmp_path / 'run'}: Permission denied" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_read_only_run_folder_is_a_clear_error(tmp_path, monkeypatch, capfd):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    run_dir.chmod(0o555)
    try:
        code, err = _main(monkeypatch, capfd, f"hydra.run.dir={run_dir}")
    finally:
        run_dir.chmod(0o755)
    assert code == 2 and "Traceback" not in err
    assert f"ovmap: error: {run_dir}" in err and "Permission denied" in err


class _FullDisk(io.StringIO):
    def write(self, text):
        raise OSError(errno.ENOSPC, "No space left on device")


def test_full_disk_names_the_file_and_stops_the_log_file_with_one_warning(
    tmp_path, monkeypatch, capfd
):
    from ovmap.utils.logs import RunLogFileHandler

    monkeypatch.setattr(RunLogFileHandler, "_open", lambda self: _FullDisk())
    write_text = pathlib.Path.write_text

    def full_for_metrics(self, *args, **kwargs):  # a write() error names no file
        if self.name.startswith(".metrics.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return write_text(self, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "write_text", full_for_metrics)
    run_dir = tmp_path / "run"
    code, err = _main(monkeypatch, capfd, f"hydra.run.dir={run_dir}")
    assert code == 2 and "Logging error" not in err and "Traceback" not in err
    assert f"ovmap: error: {run_dir / 'metrics.json'}: No space left on device" in err
    warnings = [ln for ln in err.splitlines() if ln.startswith("ovmap: warning: ")]
    assert len(warnings) == 1 and "run.log: No space left on device" in warnings[0]
    assert (run_dir / "manifests" / "synthetic_tiny_s0.json").is_file()  # the scene stays


def test_a_failed_run_leaves_no_config_and_the_fixed_rerun_runs(tmp_path, monkeypatch, capfd):
    run_dir = tmp_path / "run"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code, err = _main(monkeypatch, capfd, f"hydra.run.dir={run_dir}", "device=cuda")
    assert code == 2 and "ovmap: error: device=cuda asked for" in err
    assert not (run_dir / "config.yaml").exists()
    code, err = _main(monkeypatch, capfd, f"hydra.run.dir={run_dir}", "merge.threshold=0.5")
    assert code == 0 and (run_dir / "metrics.json").is_file()


def test_unknown_top_level_key_names_the_closest(tmp_path, monkeypatch, capfd):
    code, err = _main(monkeypatch, capfd, f"hydra.run.dir={tmp_path}", "+save_map=false")
    assert code == 2 and "unknown top-level config key 'save_map'; did you mean save_maps?" in err
    assert not (tmp_path / "config.yaml").exists()
