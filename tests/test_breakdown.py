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


def test_scores_experiment_scores_every_method(tmp_path):
    scores = _load("scores")
    register_configs()
    ap = scores._run("tiny", 0, perfect=False)
    assert set(ap) == set(SCORE_METHODS)
    assert all(0 <= v <= 100 for v in ap.values())
    assert ap["uniform"] != ap["eq5"]  # the ranking matters
    table = scores._markdown([{"scene": "tiny:0", "masks": "noisy", "ap": ap}])
    assert "tiny:0*" in table  # a scene support was chosen on
