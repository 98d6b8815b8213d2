"""Run folders that can't go stale: manifests, refusing another config's folder, cleanup.

These check our own bookkeeping (consistency), not any peer's behaviour.
"""

from __future__ import annotations

import json

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.run_folder import RunFolder, SceneOutputs, config_key, listed_masks


def _cfg(*overrides):
    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["dataset.preset=tiny", *overrides])


def _scene_files(rf: RunFolder, scene: str, masks: int = 3) -> SceneOutputs:
    """Writes a fake scene's outputs as the run writes them and returns their record."""
    bench = rf.bench_dir
    (bench / "pred_mask").mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(masks):
        rel = f"pred_mask/{scene}_{i:03d}.txt"
        (bench / rel).write_text("0\n1\n1\n")
        lines.append(f"{rel} 0 1.0\n")
    listing = bench / f"{scene}.txt"
    listing.write_text("".join(lines))
    (rf.root / "maps").mkdir(parents=True, exist_ok=True)
    (rf.root / "maps" / f"{scene}.npz").write_bytes(b"map of " + scene.encode())
    return SceneOutputs(
        scene,
        {"benchmark": listing, "map": rf.root / "maps" / f"{scene}.npz"},
        listed_masks(listing),
    )


@pytest.fixture
def rf(tmp_path) -> RunFolder:
    return RunFolder(tmp_path / "run", tmp_path / "run" / "benchmark")


def test_a_recorded_scene_is_trusted_until_a_file_changes(rf):
    rf.record(_scene_files(rf, "s0"), "k1")
    assert rf.trusted("s0", "k1", ["map", "benchmark"]) == (True, "")
    assert rf.trusted("s0", "k2", ["map"]) == (False, "made by another config")
    assert rf.trusted("s0", "k1", ["map", "picture"]) == (False, "this run also wants picture")
    mask = rf.bench_dir / "pred_mask" / "s0_001.txt"
    mask.write_text("0\n1\n")  # truncated
    ok, why = rf.trusted("s0", "k1", ["map"])
    assert not ok and "s0_001.txt changed size" in why
    mask.write_text("1\n1\n1\n")  # same size, other content
    ok, why = rf.trusted("s0", "k1", ["map"])
    assert not ok and "s0_001.txt changed" in why
    mask.unlink()
    ok, why = rf.trusted("s0", "k1", ["map"])
    assert not ok and "s0_001.txt is missing" in why
    assert rf.trusted("s1", "k1", ["map"]) == (False, "no manifest (never finished)")
    rf.manifest_path("s0").write_text("{not json")
    assert not rf.trusted("s0", "k1", ["map"])[0]


def test_forget_removes_the_manifest_then_the_scenes_files_only(rf):
    rf.record(_scene_files(rf, "a"), "k")
    rf.record(_scene_files(rf, "a_b", masks=2), "k")
    stale = rf.bench_dir / "pred_mask" / "a_007.txt"  # left by an unfinished older run
    stale.write_text("1\n")
    rf.forget("a")
    left = sorted(p.name for p in (rf.bench_dir / "pred_mask").iterdir())
    assert left == ["a_b_000.txt", "a_b_001.txt"]
    assert not rf.manifest_path("a").exists() and not (rf.bench_dir / "a.txt").exists()
    assert not (rf.root / "maps" / "a.npz").exists()
    assert rf.trusted("a_b", "k", ["map", "benchmark"])[0]


def test_start_refuses_a_folder_of_another_config_and_force_replaces_it(rf):
    old = _cfg()
    rf.start(old, force=False)
    rf.record(_scene_files(rf, "s0"), config_key(old))
    rf.finish({"ap": 0.5})
    new = _cfg("merge.threshold=0.5")
    with pytest.raises(InputError) as exc:
        rf.start(new, force=False)
    message = str(exc.value)
    assert str(rf.root) in message and "merge.threshold: 0.3 → 0.5" in message
    assert "force=true" in message
    assert (rf.root / "metrics.json").is_file()  # a refused run changes nothing
    assert OmegaConf.load(rf.root / "config.yaml").merge.threshold == 0.3
    rf.start(new, force=True)
    assert not (rf.root / "metrics.json").exists() and not rf.manifest_path("s0").exists()
    assert not list((rf.bench_dir / "pred_mask").iterdir())
    assert OmegaConf.load(rf.root / "config.yaml").merge.threshold == 0.5


def test_start_of_the_same_config_resumes_and_drops_the_old_metrics(rf):
    cfg = _cfg()
    rf.start(cfg, force=False)
    rf.record(_scene_files(rf, "s0"), config_key(cfg))
    rf.finish({"ap": 0.5})
    rf.start(_cfg("pictures=false", "dataset.seeds=[0,1]"), force=False)  # I/O and selection
    assert not (rf.root / "metrics.json").exists()  # written again when this run completes
    assert rf.trusted("s0", config_key(cfg), ["map"])[0]


def test_manifests_of_another_config_are_refused_without_a_config_file(rf):
    rf.record(_scene_files(rf, "s0"), "0123456789abcdef")
    with pytest.raises(InputError, match="s0 were made with config key"):
        rf.start(_cfg(), force=False)


def test_unreadable_config_file_is_refused(rf):
    rf.root.mkdir(parents=True)
    (rf.root / "config.yaml").write_text("a: [unclosed\n")
    with pytest.raises(InputError, match=r"config\.yaml is unreadable"):
        rf.start(_cfg(), force=False)


@pytest.mark.parametrize(
    "experiment",
    sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml")),
)
def test_config_key_survives_the_written_config_yaml(tmp_path, experiment):
    cfg = _cfg(f"experiment={experiment}")
    path = tmp_path / "config.yaml"
    path.write_text(OmegaConf.to_yaml(cfg, resolve=True))
    assert config_key(OmegaConf.to_container(OmegaConf.load(path))) == config_key(cfg)


def test_config_key_ignores_io_flags_and_scene_choice_only():
    base = config_key(_cfg())
    for same in ("pictures=false", "export_benchmark=true", "dataset.seeds=[3]", "force=true"):
        assert config_key(_cfg(same)) == base, same
    for other in ("merge.threshold=0.5", "seed=1", "dataset.preset=default"):
        assert config_key(_cfg(other)) != base, other


def test_manifest_lists_sizes_and_hashes(rf):
    rf.record(_scene_files(rf, "s0", masks=2), "k")
    data = json.loads(rf.manifest_path("s0").read_text())
    assert data["config_key"] == "k" and data["kinds"]["map"] == "maps/s0.npz"
    assert set(data["files"]) == {
        "benchmark/s0.txt",
        "benchmark/pred_mask/s0_000.txt",
        "benchmark/pred_mask/s0_001.txt",
        "maps/s0.npz",
    }
    assert all(len(r["sha1"]) == 40 and r["size"] > 0 for r in data["files"].values())
