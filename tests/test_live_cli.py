"""ovmap-live (ovmap.live.cli): streams a scene, writes snapshots and the final map, scores it."""

import json
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_dir

from ovmap.config import CONF_DIR, register_configs
from ovmap.errors import InputError
from ovmap.live.cli import latency_summary, run_live
from ovmap.map import InstanceMap

register_configs()


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(
            "live", ["dataset.preset=tiny", "+dataset.preset_overrides.frames=6", *overrides]
        )


def test_prior_stream_writes_snapshots_the_final_map_and_metrics(tmp_path, monkeypatch):
    saved = []
    original = InstanceMap.save

    def save(self, path):
        saved.append((str(path), self.provenance["num_frames"]))
        return original(self, path)

    monkeypatch.setattr(InstanceMap, "save", save)
    metrics = run_live(_cfg("live.snapshot_every=2"), tmp_path)
    latest = [n for p, n in saved if p.endswith("live/latest.npz")]
    assert latest == [2, 4, 6]  # every 2 frames, then the final map
    final = InstanceMap.load(tmp_path / "maps" / "synthetic_tiny_s0.npz")
    again = InstanceMap.load(tmp_path / "live" / "latest.npz")
    assert torch.equal(final.point_instance, again.point_instance)
    assert final.config["live"]["prior"] is True
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["frames"] == metrics["frames"] == 6 and metrics["prior"] is True
    assert metrics["add"]["p95_ms"] >= metrics["add"]["p50_ms"] > 0
    assert metrics["instances"] == final.num_instances > 1
    assert 0 < metrics["all"]["ap50"] <= 1 and "observed" not in metrics
    assert on_disk["threads"]["threads"] == "auto" and on_disk["threads"]["compute"] == 1
    assert on_disk["threads"]["torch_intra_op"] == 1 and on_disk["score_s"] >= 0
    status = json.loads((tmp_path / "live" / "status.json").read_text())
    assert status["done"] is True and status["frames"] == 6


@pytest.mark.slow
def test_no_prior_stream_with_rerun_and_queries(tmp_path):
    import rerun as rr

    cfg = _cfg(
        "experiment=live_no_prior",
        "viz=rerun",
        "embed=clip",
        "embed.encoder.model=ViT-B-32",
        "embed.encoder.pretrained=null",  # random weights: nothing downloaded
        "live.queries=[a chair]",
        "live.snapshot_every=3",
    )
    metrics = run_live(cfg, tmp_path)
    assert metrics["prior"] is False and metrics["points"] > 10_000
    assert set(metrics["observed"]) >= {"ap", "ap50", "ap25"}
    assert 0 < metrics["observed_fraction"] < 1
    hits = metrics["answers"]["a chair"]
    assert len(hits) == 3 and len(hits[0]["centre"]) == 3
    assert metrics["embedded"] > 0
    entities = {c.entity_path for c in rr.chunk.RrdReader(tmp_path / "live.rrd").stream()}
    assert {"/world/camera/image/rgb", "/world/map/instances"} <= entities
    status = json.loads((tmp_path / "live" / "status.json").read_text())
    assert status["done"] is True


def test_bad_live_configs(tmp_path):
    with pytest.raises(InputError, match="need CLIP features"):
        run_live(_cfg("live.queries=[a chair]"), tmp_path)
    with pytest.raises(InputError, match="not a scene of the dataset"):
        run_live(_cfg("live.scene=nope"), tmp_path)
    with pytest.raises(InputError, match="superpoints=felzenszwalb_cloud or none"):
        run_live(_cfg("live.prior=false"), tmp_path)


def test_cli_reports_bad_input_without_a_traceback(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "ovmap.live.cli",
            "dataset.preset=tiny",
            "live.scene=nope",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert "ovmap-live: error" in out.stderr and "Traceback" not in out.stderr


def test_latency_summary():
    s = latency_summary([0.001 * i for i in range(1, 101)])
    assert s["p50_ms"] == pytest.approx(50.5) and s["max_ms"] == pytest.approx(100.0)
    assert all(v != v for v in latency_summary([]).values())  # NaN


@pytest.mark.slow
def test_replays_a_ros_bag_without_a_prior_and_fuses_no_mesh(tmp_path):
    """A ROS 2 bag of the synthetic room replayed live (masks precomputed beside the bag, as a
    robot's segmenter would leave them): the map grows from the bag's frames alone."""
    from ovmap.segment2d import write_masks2d
    from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
    from ovmap.testing import write_rosbag

    room = make_synthetic_scene("tiny", seed=0, frames=8)
    bag = write_rosbag(room, tmp_path / "office", 2)
    segmenter = SimulatedSegmenter()
    for i in range(len(room.frames)):
        write_masks2d(tmp_path / "office_ovmap" / "masks2d", f"{i:06d}", segmenter(room.frames[i]))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "live",
            [
                "dataset=rosbag",
                f"dataset.path={bag}",
                "segmenter=precomputed",
                "experiment=live_no_prior",
                "live.snapshot_every=4",
            ],
        )
    metrics = run_live(cfg, tmp_path / "run")
    assert metrics["frames"] == 8 and metrics["instances"] > 3 and metrics["points"] > 10_000
    assert "all" not in metrics  # a bag has no ground truth
    assert not any((tmp_path / "office_ovmap").glob("*.ply"))  # no TSDF mesh was fused
    imap = InstanceMap.load(tmp_path / "run" / "maps" / "office.npz")
    assert imap.provenance["prior"] is False
