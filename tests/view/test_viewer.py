"""ovmap-view end to end: the viser page serves a map, answers queries, shows a best view,
follows a live run's snapshots, and draws the instance colours in a real (headless) browser."""

import hashlib
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ovmap.compare import pair_palette
from ovmap.live.folder import LATEST
from ovmap.map import InstanceMap
from ovmap.synthetic import make_synthetic_scene
from ovmap.testing.browser import find_browser, screenshot
from ovmap.view.app import Viewer
from ovmap.view.source import ViewSource
from ovmap.view_cli import latest_run, main

CONFIG = {
    "dataset": {"_target_": "ovmap.synthetic.dataset.SyntheticDataset", "preset": "tiny"},
    "eval": {"benchmark": "class_agnostic", "base": "scannet200"},
}


class HashEncoder:
    """A text encoder without weights: each text a fixed pseudo-random unit vector, so an
    instance whose feature is a text's vector is that text's top hit."""

    def __init__(self, channels=16):
        self.channels = channels

    def vector(self, text):
        seed = int(hashlib.sha1(text.encode()).hexdigest()[:8], 16)
        v = torch.randn(self.channels, generator=torch.Generator().manual_seed(seed))
        return torch.nn.functional.normalize(v, dim=0)

    def encode_text(self, texts):
        return torch.stack([self.vector(t) for t in texts])


ENC = HashEncoder()


@pytest.fixture(scope="module")
def scene():
    return make_synthetic_scene("tiny", seed=0)


def _map(scene, shift=0):
    """The GT instances as a map (walls and floor merged into one: a false positive under
    ScanNet200's protocol is not possible there, they are void), features from ENC: instance
    3 is 'a water purifier'."""
    gt = scene.gt.instance_ids
    ids, inverse = torch.unique(gt, return_inverse=True)
    pi = torch.where(gt > 0, (inverse + shift) % ids.numel(), torch.full_like(gt, -1))
    k = ids.numel()
    feats = torch.stack([ENC.vector(f"object {i}") for i in range(k)])
    feats[3] = ENC.vector("a water purifier")
    best = torch.full((k,), 5, dtype=torch.int64)
    return InstanceMap(
        scene.name, scene.points, scene.colors, pi, torch.linspace(1, 0.2, k), feats, best,
        config=CONFIG,
    )  # fmt: skip


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory, scene):
    root = tmp_path_factory.mktemp("run")
    _map(scene).save(root / "maps" / f"{scene.name}.npz")
    return root


def test_viewer_serves_queries_and_best_views(run_folder, scene):
    viewer = Viewer(ViewSource(run_folder, encoder=ENC), port=0)
    try:
        assert viewer.port > 0 and viewer.url.startswith("http://127.0.0.1:")
        assert viewer.mode.value == "errors"  # ground truth found: error colours first
        assert "class-agnostic AP 100.0" in viewer.title.content  # the GT as the map
        assert viewer.view.labels is not None  # semantic labels from the encoder
        hits = viewer.run_query("a water purifier")
        assert hits[0] == 3 and len(hits) == 5
        assert "'a water purifier'" in viewer.answer.content
        viewer.select(3)
        assert viewer.selected == 3 and "instance 3" in viewer.instance_info.content
        assert viewer.crop.image.shape[0] > 8 and viewer.frame_image.image.shape[:2] == tuple(
            scene.frames[5].rgb.shape[:2]
        )
        viewer.show_frusta.value = True
        viewer._draw_frusta()  # the checkbox's callback runs on a client's change; call it here
        assert len(viewer._frusta) == len(scene.frames)
        viewer.mode.value = "semantic"
        viewer.refresh()
        viewer.select(-1)
        assert viewer.selected == -1
    finally:
        viewer.close()


def test_a_map_on_other_points_than_its_scene_is_said_so(tmp_path, scene):
    """A map made on the exact mesh whose config rebuilds the reconstructed one: the GT is
    carried by nearest neighbour (plausible-looking), so the view says the two differ."""
    imap = _map(scene)
    imap.save(tmp_path / "same.npz")
    assert (
        "points are not" not in ViewSource(tmp_path / "same.npz").load(tmp_path / "same.npz").note
    )
    imap.config = {**CONFIG, "dataset": {**CONFIG["dataset"], "mesh": "reconstructed"}}
    imap.save(tmp_path / "other.npz")
    note = ViewSource(tmp_path / "other.npz").load(tmp_path / "other.npz").note
    assert f"the map's {scene.points.shape[0]} points are not the" in note
    assert "nearest neighbour" in note


def test_query_without_features_or_encoder(tmp_path, scene):
    imap = _map(scene)
    imap.features = None
    imap.save(tmp_path / "m.npz")
    viewer = Viewer(ViewSource(tmp_path / "m.npz", encoder=ENC), port=0)
    try:
        assert viewer.run_query("a chair") == []
        assert "no CLIP features" in viewer.answer.content
    finally:
        viewer.close()
    imap = _map(scene)
    imap.config = {**CONFIG, "embed": {"model": "ViT-B-32", "pretrained": "no-such-tag"}}
    imap.save(tmp_path / "m.npz")
    viewer = Viewer(ViewSource(tmp_path / "m.npz"), port=0)
    try:
        assert viewer.run_query("a chair") == []
        assert "not available here" in viewer.answer.content
    finally:
        viewer.close()


def test_follows_a_live_run(tmp_path, scene):
    live = tmp_path / "live"
    live.mkdir()
    viewer = Viewer(ViewSource(tmp_path, encoder=ENC), port=0, poll_s=0.1)
    try:
        assert viewer.view is None and "waiting for" in viewer.note.content
        _map(scene).save(live / LATEST)
        _wait(lambda: viewer.view is not None)
        first = viewer.view.imap.point_instance.clone()
        _map(scene, shift=1).save(live / LATEST)  # the next snapshot lands
        _wait(lambda: not torch.equal(viewer.view.imap.point_instance, first))
        assert "following the live run" in viewer.title.content
    finally:
        viewer.close()


def _wait(cond, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError("the viewer did not pick up the new snapshot")


def test_cli_errors(tmp_path, capsys, monkeypatch):
    assert main([str(tmp_path / "nope")]) == 2
    assert "no run folder or map file" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path)
    assert main([]) == 2
    assert "no run under ./outputs" in capsys.readouterr().err
    assert main([str(tmp_path), "--port", "70000"]) == 2
    assert main([str(tmp_path), "--top-k", "0"]) == 2


def test_cli_serves_the_newest_run_and_stops(tmp_path, run_folder, capsys, monkeypatch):
    older = tmp_path / "outputs" / "2026-12-01" / "09-00-00"
    newer = tmp_path / "outputs" / "2026-12-02" / "09-00-00"
    for d in (older, newer):
        shutil.copytree(run_folder, d)
    os.utime(older, (1, 1))
    assert latest_run(tmp_path / "outputs") == newer
    monkeypatch.chdir(tmp_path)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("rc", main(["--port", "0"], serve_for=1.0)))
    t.start()
    t.join(120)
    assert out.get("rc") == 0
    assert f"serving {Path('outputs/2026-12-02/09-00-00')}" in capsys.readouterr().out


BROWSER_SKIP = (
    "no Chromium to load the page: scripts/setup.sh installs Debian's `chromium` package; "
    "where apt cannot, set OVMAP_CHROMIUM to a Chromium-family browser"
)


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory, scene):
    """A real OV-MAP map of the tiny scene (the paper's config, simulated noisy masks), with
    ENC features so the page has labels: false positives, misses and merges included."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        # The module's scene (make_synthetic_scene's exact mesh), so the map's config describes
        # it; per-frame mask errors, which leave the page many matched pairs to colour.
        overrides = ["dataset.mesh=exact", "segmenter.errors=iid"]
        cfg = compose("config", ["experiment=ovmap_paper", "dataset.preset=tiny", *overrides])
    imap = instantiate(cfg.pipeline).run(scene, instantiate(cfg.segmenter))
    imap.features = torch.stack([ENC.vector(f"object {i}") for i in range(imap.num_instances)])
    imap.config = OmegaConf.to_container(cfg, resolve=True)
    root = tmp_path_factory.mktemp("pipeline_run")
    imap.save(root / "maps" / f"{scene.name}.npz")
    return root


@pytest.mark.slow
@pytest.mark.skipif(find_browser() is None, reason=BROWSER_SKIP)
def test_page_in_headless_chromium(tmp_path, pipeline_run):
    """The real page, loaded by Chromium from a free localhost port, shows the cloud in the
    error colours of the matched pairs of a real map. Set OVMAP_VIEWER_SCREENSHOT to keep the
    picture (the README's comes from here)."""
    viewer = Viewer(ViewSource(pipeline_run, encoder=ENC), port=0, point_size=0.03)
    c = viewer.view.comparison
    assert c.num_matched >= 8 and int(c.false_positive.sum()) + int(c.missed.sum()) > 0
    pairs = pair_palette(c.gt_ids.numel())[c.gt_match >= 0].numpy().astype(np.int64)

    def pairs_drawn(img):  # the matched pairs' colours, exactly (flat shading), 20+ px each
        img = img.astype(np.int64)
        present = [int((np.abs(img - p).max(-1) <= 2).sum()) for p in pairs]
        return sum(n >= 20 for n in present) >= 5

    try:
        shot = screenshot(viewer.url, tmp_path / "viewer.png", size=(1280, 800), until=pairs_drawn)
    finally:
        viewer.close()
    assert pairs_drawn(np.asarray(Image.open(shot).convert("RGB")))
    keep = os.environ.get("OVMAP_VIEWER_SCREENSHOT")
    if keep:
        Path(keep).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, keep)
