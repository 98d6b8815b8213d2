"""A ScanNet-format scene (written from the synthetic generator) through `dataset=scannet
segmenter=precomputed`, scored by `ovmap-eval` from the exported benchmark files."""

import json

import pytest

from ovmap.segment2d import write_masks2d
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
from ovmap.testing import write_scannet_scene


@pytest.mark.slow
def test_scannet_layout_precomputed_masks_and_ovmap_eval(tmp_path, scripts):
    scene = make_synthetic_scene("tiny", seed=0)
    data = tmp_path / "scannet"
    folder = write_scannet_scene(scene, data)
    segmenter = SimulatedSegmenter(noise=0.0)
    for i in range(len(scene.frames)):  # masks made "elsewhere", in the interchange format
        frame = scene.frames[i]
        write_masks2d(folder / "masks2d", str(frame.index), segmenter(frame))
    out = tmp_path / "run"
    scripts.run(
        "ovmap",
        "experiment=ovmap_paper",
        "dataset=scannet",
        f"dataset.root={data}",
        f"dataset.scenes=[{scene.name}]",
        "dataset.split=null",
        "dataset.frame_stride=1",
        "segmenter=precomputed",
        "export_benchmark=true",
        "pictures=false",
        f"cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={out}",
    )
    metrics = json.loads((out / "metrics.json").read_text())
    # perfect masks through the paper's pipeline: 0.64 measured; the release's kNN-80 post
    # smoothing eats small objects (the framework's default pipeline gets 0.97 on this scene)
    assert metrics["ap50"] >= 0.55
    cached = tmp_path / "cache" / scene.name
    assert list(cached.rglob("*.npy"))  # synthetic depth is cached ...
    assert not list(cached.rglob("*.png"))  # ... precomputed masks are not copied
    again = scripts.eval_class_agnostic(
        out / "benchmark", out / "benchmark" / "gt", tmp_path / "e.json"
    )
    assert again["ap"] == pytest.approx(metrics["ap"]) and again["ap50"] == pytest.approx(
        metrics["ap50"]
    )
