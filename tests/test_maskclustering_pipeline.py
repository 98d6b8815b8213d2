"""MaskClustering as released (pipeline=maskclustering, experiment=baseline_maskclustering):
wiring, errors, the map against the stage's objects, end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.pipeline import MaskClusteringPipeline
from ovmap.run import run
from ovmap.stages import DepthStage, MaskClusteringStage, MergeStage
from ovmap.stages.maskclustering import released_nearest_resize
from ovmap.synthetic import make_synthetic_scene

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", ["dataset.preset=tiny", *overrides])


def test_baseline_experiment_is_maskclustering_as_released():
    pipe = instantiate(_cfg("experiment=baseline_maskclustering").pipeline)
    assert isinstance(pipe, MaskClusteringPipeline) and pipe.depth.mode == "raw"
    m = pipe.merge
    assert (m.visible_threshold, m.contained_threshold, m.undersegment_threshold) == (0.3, 0.8, 0.3)
    assert (m.consensus_threshold, m.disappear_points, m.point_filter) == (0.9, 500, 0.5)
    assert (m.coverage, m.radius, m.few_points, m.overlap) == (0.3, 0.03, 25, 0.8)
    assert (m.depth_scale, m.mask_grid) == (1000.0, "released")


def test_wrong_merges_and_settings_are_input_errors():
    with pytest.raises(InputError, match="needs merge=maskclustering"):
        MaskClusteringPipeline(DepthStage("raw"), MergeStage())
    with pytest.raises(InstantiationException) as e:
        instantiate(_cfg("pipeline=maskclustering").pipeline)  # merge=ovmap left in place
    assert "experiment=baseline_maskclustering" in str(e.value.__cause__)
    with pytest.raises(InstantiationException) as e:
        instantiate(_cfg("merge=maskclustering").pipeline)  # OV-MAP's pipeline
    assert "merge=consensus" in str(e.value.__cause__)
    for kw, match in (
        ({"point_filter": 1.5}, "merge.point_filter"),
        ({"radius": 0.0}, "merge.radius"),
        ({"few_points": 0}, "merge.few_points"),
        ({"mask_grid": "bilinear"}, "merge.mask_grid"),
        ({"consensus_threshold": 0.0}, "merge.consensus_threshold"),
    ):
        with pytest.raises(InputError, match=match):
            MaskClusteringStage(**kw)


# OpenCV 5.1's INTER_NEAREST source rows then columns for (source size, target size), as int32
# bytes hashed (sha256, first 16 hex digits): recorded with cv2, checked without it
OPENCV_NEAREST = {
    ((968, 1296), (480, 640)): "6ca5460b9c052495",
    ((480, 640), (968, 1296)): "22055f55747e6f08",
    ((1440, 1920), (192, 256)): "b7b8a986385912fd",
}


@pytest.mark.parametrize("sizes", list(OPENCV_NEAREST))
def test_released_nearest_resize_takes_opencvs_source_pixels(sizes):
    """The source row and column of every target pixel are OpenCV's (recorded with cv2)."""
    import hashlib

    (h, w), target = sizes
    rows = released_nearest_resize(torch.arange(h)[:, None].expand(h, 3), (target[0], 3))[:, 0]
    cols = released_nearest_resize(torch.arange(w)[None, :].expand(3, w), (3, target[1]))[0]
    both = np.concatenate([rows.numpy(), cols.numpy()]).astype(np.int32).tobytes()
    assert hashlib.sha256(both).hexdigest()[:16] == OPENCV_NEAREST[sizes]


def test_released_nearest_resize_is_opencvs_nearest():
    cv2 = pytest.importorskip("cv2", reason="OpenCV's INTER_NEAREST is the reference")
    labels = torch.randint(0, 200, (968, 1296), generator=torch.Generator().manual_seed(0))
    want = cv2.resize(labels.numpy().astype(np.uint8), (640, 480), interpolation=cv2.INTER_NEAREST)
    got = released_nearest_resize(labels, (480, 640))
    assert got.numpy().astype(np.uint8).tolist() == want.tolist()


@pytest.fixture(scope="module")
def tiny_run():
    scene = make_synthetic_scene("tiny", seed=0)
    cfg = _cfg("experiment=baseline_maskclustering")
    pipe = instantiate(cfg.pipeline)
    imap = pipe.run(scene, instantiate(cfg.segmenter))
    return scene, pipe, imap


def test_map_gives_each_point_the_smallest_object_holding_it(tiny_run):
    """The map is a partition of the trace's (possibly overlapping) objects; every object is a
    subset of its masks' claims; the records say what was kept."""
    scene, pipe, imap = tiny_run
    trace = pipe.trace
    k = len(trace.objects)
    assert k >= 3 and imap.num_instances == k and torch.equal(imap.scores, torch.ones(k))
    assert (imap.best_view == -1).all()
    size = [o.shape[0] for o in trace.objects]
    holders: dict[int, list[int]] = {}
    node_of = {key: n for n, node in enumerate(trace.nodes) for key in node}
    for i, obj in enumerate(trace.objects):  # a piece of one cluster's claimed points
        nodes = {node_of[(f, m)] for f, m, _ in trace.object_masks[i]}
        assert len(nodes) == 1 and len(trace.object_masks[i]) >= 2
        claimed = np.concatenate([trace.claims[key] for key in trace.nodes[nodes.pop()]])
        assert np.isin(obj, claimed).all()
        for p in obj.tolist():
            holders.setdefault(p, []).append(i)
    want = torch.full((scene.num_points,), -1, dtype=torch.int64)
    for p, objs in holders.items():
        want[p] = min(objs, key=lambda i: (size[i], i))
    assert torch.equal(imap.point_instance, want)
    prov = imap.provenance
    assert prov["pipeline"] == "maskclustering" and prov["num_objects"] == k
    assert prov["points_in_several_objects"] == sum(len(v) > 1 for v in holders.values())
    assert prov["num_masks"] == len(trace.claims) >= sum(len(n) for n in trace.nodes)


@pytest.mark.slow
def test_baseline_maskclustering_end_to_end(tmp_path):
    ap = run(_cfg("experiment=baseline_maskclustering"), tmp_path)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["ap"] == pytest.approx(ap) and 0.0 < ap < 1.0
    imap = InstanceMap.load(next((tmp_path / "maps").glob("*.npz")))
    assert imap.provenance["pipeline"] == "maskclustering" and imap.num_instances >= 3
