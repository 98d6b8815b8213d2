"""experiments/breakdown.py and experiments/scores.py: where instances are lost, and each score,
on the tiny synthetic scene."""

import importlib.util
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ovmap.compare import compare_instances
from ovmap.config import CONF_DIR, register_configs
from ovmap.stages.score import SCORE_METHODS
from ovmap.synthetic import make_synthetic_scene

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_breakdown_accounts_for_every_gt_instance():
    breakdown = _load("breakdown")
    register_configs()
    scene = make_synthetic_scene("tiny", seed=0)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", ["experiment=ovmap_paper", "dataset.preset=tiny"])
    pipeline = instantiate(cfg.pipeline)
    rows = breakdown.breakdown(pipeline, scene, instantiate(cfg.segmenter))
    imap_ids = pipeline.trace.post.point_instance
    final = compare_instances(imap_ids, scene.gt.instance_ids)
    assert len(rows) == final.gt_ids.numel()
    stages = [r["stage"] for r in rows]
    assert stages.count("matched") == final.num_matched
    assert set(stages) <= set(breakdown.STAGES) and len(set(stages)) >= 2  # noisy masks lose some
    for r in rows:  # (voting can rescue an instance no group matched: superpoints fill it in)
        if r["stage"] == "merge":
            assert r["best_group_iou"] <= 0.5  # no group matched it
        elif r["stage"] != "matched":
            assert r["best_group_iou"] > 0.5
    table = breakdown._markdown([{"scene": "tiny:0", "masks": "noisy", "instances": rows}])
    assert "| tiny:0 | noisy |" in table


def test_scores_experiment_scores_every_method():
    scores = _load("scores")
    register_configs()
    ap = scores._run(
        "tiny:0", "ovmap_paper", "noisy", Path("unused"), "reconstructed", "consistent"
    )
    assert set(ap) == {*SCORE_METHODS, "oracle"}
    assert all(0 <= v <= 100 for v in ap.values())
    assert ap["uniform"] != ap["eq5"]  # the ranking matters
    assert ap["oracle"] >= max(ap[m] for m in SCORE_METHODS)  # ranked by the answer
    perfect = scores._run(
        "tiny:0", "ovmap_paper", "perfect", Path("unused"), "reconstructed", "consistent"
    )
    assert perfect["uniform"] > ap["uniform"]
    rows = [
        {"scene": "tiny:0", "experiment": "ovmap_paper", "masks": m, "ap": a}
        for m, a in (("noisy", ap), ("perfect", perfect))
    ]
    table = scores._markdown(rows)
    assert "| tiny:0* | ovmap_paper | noisy |" in table  # a scene support was chosen on
    share = 100 * ap["uniform"] / perfect["uniform"]
    assert f"| ovmap_paper (uniform) | synthetic, chosen on (1) | {ap['uniform']:.1f} |" in table
    assert f"{share:.0f} % |" in table


def test_scores_experiment_reads_its_scannet_format_scenes_back(tmp_path, monkeypatch):
    """The ScanNet-format path: the scene and its noisy and perfect masks written once, read
    back through dataset=scannet segmenter=precomputed (the tiny preset here for speed)."""
    scores = _load("scores")
    register_configs()
    monkeypatch.setattr(scores, "SCANNET_PRESET", "tiny")
    monkeypatch.setattr(scores, "SCANNET_OVERRIDES", {})
    setting = ("reconstructed", "consistent")
    noisy = scores._run("scannet-format:0", "ovmap_paper", "noisy", tmp_path, *setting)
    name = make_synthetic_scene("tiny", seed=0).name
    root = tmp_path / "reconstructed_consistent"  # one folder of scenes per setting
    folder = root / "scans" / name
    assert (root / f"{name}.done").is_file()
    assert len(list((folder / "masks2d").glob("*.png"))) == len(list(folder.glob("depth/*.png")))
    perfect = scores._run("scannet-format:0", "ovmap_paper", "perfect", tmp_path, *setting)
    assert set(noisy) == {*SCORE_METHODS, "oracle"}
    assert perfect["uniform"] > noisy["uniform"]  # the two mask folders differ
    again = scores._run("scannet-format:0", "ovmap_paper", "noisy", tmp_path, *setting)
    assert again == noisy  # written once


def test_breakdown_switches_each_corruption_off_by_a_real_segmenter_option():
    breakdown = _load("breakdown")
    register_configs()
    assert set(breakdown.CORRUPTIONS) == {"iid", "consistent"}
    for errors, corruptions in breakdown.CORRUPTIONS.items():
        for overrides in corruptions.values():
            with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
                cfg = compose(
                    "config", ["experiment=ovmap_plus", f"segmenter.errors={errors}", *overrides]
                )
            segmenter = instantiate(cfg.segmenter)
            for override in overrides:
                key, value = override.removeprefix("segmenter.").split("=")
                assert float(getattr(segmenter, key)) == float(value)
    table = breakdown._corruption_markdown(
        {"a:0": {"all": 50.0, "no x": 60.0}, "a:1": {"all": 40.0, "no x": 44.0}}, "ovmap_plus"
    )
    assert "| mean | 45.0 | 52.0 |" in table and "| gain | +0.0 | +7.0 |" in table
