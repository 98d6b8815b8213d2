"""The semantic wiring end to end, with the simulated encoder at zero noise (``embed=simulated``).

Perfect masks, masked best-view crops: every crop shows one object, so its feature is exactly its
class's text feature and each instance must be labelled with the class that dominates its 3D
points. Then the semantic table the job printed (AP, head, common, tail) must equal the one the
evaluator gives for the same benchmark files with those dominant classes written in directly,
with every prediction scored 1.0 (the paper's evaluation) and ranked by the class similarity and
by score × similarity.
The identity runs features → class names → benchmark ids → head / common / tail, so a wrong
class id, split or ranking fails it. Instances dominated by a class outside the benchmark (wall,
floor, unannotated) have no right answer: both tables keep the job's label for them.
"""

import json

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from eval.api import evaluate
from eval.benchmarks import get_benchmark
from eval.io import (
    find_scene_files,
    iter_scenes,
    read_ids_txt,
    read_mask_txt,
    read_prediction_list,
    write_predictions,
)
from ovmap.config import CONF_DIR, register_configs
from ovmap.run import run

SCENE = "synthetic_tiny_s0"


@pytest.mark.slow
@pytest.mark.parametrize("score", ["uniform", "similarity", "product"])
def test_labels_are_the_dominant_gt_class_and_the_table_is_the_evaluators(tmp_path, score):
    register_configs()
    overrides = [
        "dataset.preset=tiny",
        "segmenter.noise=0",
        "embed=simulated",
        "embed.encoder.noise=0",
        "embed.crop=mask_box_masked",
        "eval=scannet200",
        f"eval.semantic_score={'instance' if score == 'uniform' else score}",
        f"eval.uniform_scores={score == 'uniform'}",
        "export_benchmark=true",
        "pictures=false",
        "save_maps=false",
    ]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides)
    out = tmp_path / "run"
    run(cfg, out)
    metrics = json.loads((out / "metrics.json").read_text())
    bench = out / "benchmark"
    gt = read_ids_txt(bench / "gt" / f"{SCENE}.txt")
    classes = set(get_benchmark("scannet200").class_ids)
    entries = read_prediction_list(bench / f"{SCENE}.txt")
    masks = np.stack([read_mask_txt(e.mask_path, gt.shape[0]) for e in entries])
    labels, checked = [], 0
    for e, mask in zip(entries, masks):
        values, counts = np.unique(gt[mask] // 1000, return_counts=True)
        dominant = int(values[np.argmax(counts)])
        if dominant in classes:
            assert e.label_id == dominant, (e.mask_path, e.label_id, dict(zip(values, counts)))
            checked += 1
        labels.append(dominant if dominant in classes else e.label_id)
    assert checked >= 10  # the tiny scene's objects of benchmark classes

    direct = tmp_path / "direct"
    write_predictions(direct, SCENE, masks, np.array(labels), np.array([e.score for e in entries]))
    (direct / "gt").mkdir()
    (direct / "gt" / f"{SCENE}.txt").write_text((bench / "gt" / f"{SCENE}.txt").read_text())
    result = evaluate(iter_scenes(find_scene_files(direct / "gt", direct)), "scannet200")
    table = result.summary()
    for key in ("ap", "ap50", "ap25", "head", "common", "tail"):
        want = None if np.isnan(table[key]) else table[key]  # metrics.json writes NaN as null
        assert metrics[key] == pytest.approx(want, abs=1e-12), key
    assert metrics["ap"] > 0.5
