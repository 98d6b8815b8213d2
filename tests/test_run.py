"""The main job end to end on the tiny synthetic scene, as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hydra import compose, initialize_config_dir

from eval.io import write_ids_txt
from ovmap.config import CONF_DIR
from ovmap.data.synthetic import make_synthetic_scene
from ovmap.map import InstanceMap
from ovmap.run import run

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_ovmap_console_script_writes_run_folder(tmp_path):
    out = tmp_path / "run"
    exe = Path(sys.executable).with_name("ovmap")
    proc = subprocess.run(
        [
            str(exe),
            "dataset.preset=tiny",
            f"hydra.run.dir={out}",
            "export_benchmark=true",
            "export_ply=true",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "AP50" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["benchmark"] == "class_agnostic" and metrics["num_scenes"] == 1
    assert 0.0 <= metrics["ap25"] <= 1.0
    assert (out / "config.yaml").is_file() and (out / ".hydra" / "config.yaml").is_file()
    imap = InstanceMap.load(out / "maps" / "synthetic_tiny_s0.npz")
    assert imap.num_instances > 0 and imap.config["dataset"]["preset"] == "tiny"
    assert (out / "pictures" / "synthetic_tiny_s0.png").stat().st_size > 1000
    assert (out / "ply" / "synthetic_tiny_s0.ply").stat().st_size > 1000
    # The exported ScanNet benchmark files score the same with ovmap-eval.
    scene = make_synthetic_scene("tiny", seed=0)
    write_ids_txt(tmp_path / "gt" / "synthetic_tiny_s0.txt", scene.gt.instance_ids.numpy())
    proc = subprocess.run(
        [
            str(exe.with_name("ovmap-eval")),
            "--pred-dir",
            str(out / "benchmark"),
            "--gt-dir",
            str(tmp_path / "gt"),
            "--benchmark",
            "class_agnostic",
            "--out",
            str(tmp_path / "m.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    again = json.loads((tmp_path / "m.json").read_text())
    assert again["ap"] == pytest.approx(metrics["ap"]) and again["ap25"] == pytest.approx(
        metrics["ap25"]
    )


@pytest.mark.slow
def test_bad_override_is_a_clear_error(tmp_path):
    exe = Path(sys.executable).with_name("ovmap")
    proc = subprocess.run(
        [str(exe), "dataset.preset=huge", f"hydra.run.dir={tmp_path}"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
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
def test_depth_ablation_sweep_runs_as_hydra_multirun(tmp_path):
    exe = Path(sys.executable).with_name("ovmap")
    proc = subprocess.run(
        [
            str(exe),
            "experiment=ovmap_paper",
            "sweep=depth_ablation",
            "dataset.preset=tiny",
            "pictures=false",
            "save_maps=false",
            f"hydra.sweep.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = sorted(tmp_path.glob("*/metrics.json"))
    assert len(runs) == 3
    modes = {yaml.safe_load((p.parent / "config.yaml").read_text())["depth"]["mode"] for p in runs}
    assert modes == {"raw", "synthetic", "supplemented"}
