"""The main job end to end on the tiny synthetic scene, as a user runs it."""

import json

import numpy as np
import pytest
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
    assert 0.0 <= metrics["ap25"] <= 1.0
    assert (out / "config.yaml").is_file() and (out / ".hydra" / "config.yaml").is_file()
    imap = InstanceMap.load(out / "maps" / "synthetic_tiny_s0.npz")
    assert imap.num_instances > 0 and imap.config["dataset"]["preset"] == "tiny"
    assert (out / "pictures" / "synthetic_tiny_s0.png").stat().st_size > 1000
    assert (out / "ply" / "synthetic_tiny_s0.ply").stat().st_size > 1000
    # The exported ScanNet benchmark files score the same with ovmap-eval.
    scene = make_synthetic_scene("tiny", seed=0)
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
    from ovmap.run import shard_scenes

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
