"""EmbedStage end to end: a fake mean-colour encoder and the real open_clip path (ViT-B-32)."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from ovmap.data.types import Scene
from ovmap.embed.clip import ClipEncoder, load_open_clip
from ovmap.embed.stage import EmbedStage
from ovmap.errors import InputError
from ovmap.testing.scenes import upscale_color


class MeanColour(ClipEncoder):
    """Feature of a crop = its mean RGB (L2-normalised); records batch sizes."""

    image_size, dim, device = 1, 3, torch.device("cpu")

    def __init__(self):
        self.batches: list[int] = []

    def preprocess(self, crop: Tensor) -> Tensor:
        return crop.float().mean(dim=(0, 1)).reshape(3, 1, 1)

    def encode_images(self, images: Tensor) -> Tensor:
        self.batches.append(images.shape[0])
        return torch.nn.functional.normalize(images.flatten(1), dim=-1)

    def encode_text(self, texts: list[str]) -> Tensor:
        raise NotImplementedError


def _squares():
    from test_embed_views import _two_square_scene

    imap, frames = _two_square_scene()
    scene = Scene("squares", imap.points, imap.colors, None, frames)
    return imap, scene


def test_fake_encoder_gives_each_object_its_colour():
    imap, scene = _squares()
    enc = MeanColour()
    feats = EmbedStage(enc, levels=1, batch_size=1)(imap, scene)
    assert feats.shape == (3, 3) and feats.dtype == torch.float32
    torch.testing.assert_close(feats[0], torch.tensor([1.0, 0, 0]))
    torch.testing.assert_close(feats[1], torch.tensor([0, 1.0, 0]))
    assert feats[2].abs().sum() == 0  # behind the camera: no crop, zero feature
    assert enc.batches == [1, 1]


def test_a_map_without_best_views_warns_and_topk_still_finds_views(caplog):
    """A map with no instance's best view (as pipeline=sam3d makes them): ``views="best"``
    gives zero features, with a warning that names the map and the way out."""
    import dataclasses
    import logging

    imap, scene = _squares()
    bare = dataclasses.replace(imap, best_view=torch.full_like(imap.best_view, -1))
    with caplog.at_level(logging.WARNING, logger="ovmap.embed.stage"):
        feats = EmbedStage(MeanColour(), levels=1)(bare, scene)
    assert feats.abs().sum() == 0
    assert "no instance's best view" in caplog.text and "embed.views=topk" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="ovmap.embed.stage"):
        EmbedStage(MeanColour(), levels=1)(imap, scene)
        topk = EmbedStage(MeanColour(), views="topk", top_k=1, levels=1)(bare, scene)
    assert "best view" not in caplog.text
    assert topk[:2].abs().sum() > 0  # the squares in front of the camera are found


def test_topk_views_batched_and_averaged(tiny, tiny_imap):
    scene, _, _ = tiny
    enc = MeanColour()
    stage = EmbedStage(enc, views="topk", top_k=3, levels=3, batch_size=16)
    feats = stage(tiny_imap, scene)
    vc = stage.crops(tiny_imap, scene)
    assert sum(enc.batches) == len(vc.crops) and max(enc.batches) == 16
    # each feature is the renormalised mean of its crops' mean colours
    for i in range(tiny_imap.num_instances):
        own = [
            torch.nn.functional.normalize(c.float().mean((0, 1)), dim=0)
            for c, j in zip(vc.crops, vc.instance)
            if j == i
        ]
        expect = torch.nn.functional.normalize(torch.stack(own).sum(0), dim=0)
        torch.testing.assert_close(feats[i], expect)


@pytest.mark.parametrize("batch_size", [1, 5, 64])
def test_preprocess_workers_give_the_same_features_in_order(tiny, tiny_imap, batch_size):
    scene, _, _ = tiny
    kw = dict(views="topk", top_k=3, levels=2, batch_size=batch_size)
    inline, threaded = MeanColour(), MeanColour()
    want = EmbedStage(inline, **kw)(tiny_imap, scene)
    stage = EmbedStage(threaded, preprocess_workers=3, **kw)
    assert torch.equal(stage(tiny_imap, scene), want)
    assert threaded.batches == inline.batches  # same batches, in the same order
    crops = stage.crops(tiny_imap, scene).crops
    assert torch.equal(stage.encode_crops(crops), EmbedStage(inline, **kw).encode_crops(crops))
    assert stage.encode_crops([]).shape == (0, 3)


def test_bad_arguments():
    with pytest.raises(InputError, match="views"):
        EmbedStage(MeanColour(), views="all")
    with pytest.raises(InputError, match="batch_size"):
        EmbedStage(MeanColour(), batch_size=0)
    with pytest.raises(InputError, match="preprocess_workers"):
        EmbedStage(MeanColour(), preprocess_workers=-1)


@pytest.fixture(scope="module")
def b32():
    return load_open_clip("ViT-B-32", pretrained=None)


def test_open_clip_end_to_end_on_tiny_scene(b32, tiny, tiny_imap):
    scene, _, _ = tiny
    stage = EmbedStage(b32, views="best", levels=1, batch_size=8)
    feats = stage(tiny_imap, scene)
    assert feats.shape == (tiny_imap.num_instances, 512) and feats.dtype == torch.float32
    torch.testing.assert_close(feats.norm(dim=1), torch.ones(tiny_imap.num_instances))
    torch.testing.assert_close(stage(tiny_imap, scene), feats, rtol=0, atol=0)
    # batching does not change the features
    one = EmbedStage(b32, views="best", levels=1, batch_size=64)(tiny_imap, scene)
    torch.testing.assert_close(one, feats, rtol=1e-4, atol=1e-5)
    text = b32.encode_text(["a chair"])
    assert (feats @ text.T).shape == (tiny_imap.num_instances, 1)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_open_clip_on_cuda_matches_cpu(b32, tiny, tiny_imap):
    scene, _, _ = tiny
    gpu = load_open_clip("ViT-B-32", pretrained=None, device="cuda")
    gpu.model.load_state_dict(b32.model.state_dict())  # the same random weights
    cpu_feats = EmbedStage(b32, views="best", batch_size=8)(tiny_imap, scene)
    gpu_feats = EmbedStage(gpu, views="best", batch_size=8)(tiny_imap, scene)
    assert gpu_feats.device.type == "cpu"
    torch.testing.assert_close(gpu_feats, cpu_feats, rtol=1e-3, atol=1e-3)
    assert gpu.encode_text(["a chair"]).device.type == "cuda"


def test_large_crops_are_shrunk_as_cut_without_changing_features(b32, tiny, tiny_imap, monkeypatch):
    scene, _, _ = tiny
    big = upscale_color(scene, 4)  # 960×1280 colour, like ScanNet's
    stage = EmbedStage(b32, views="topk", top_k=2, levels=3, batch_size=32)
    vc = stage.crops(tiny_imap, big)
    s = b32.image_size
    assert all(c.shape[0] * c.shape[1] <= s * s for c in vc.crops)
    assert any(c.shape[:2] == (s, s) for c in vc.crops)  # some were shrunk
    feats = stage(tiny_imap, big)
    monkeypatch.setattr(b32, "shrink", lambda crop: crop)  # keep whole crops
    raw = stage.crops(tiny_imap, big)
    assert max(c.shape[0] * c.shape[1] for c in raw.crops) > 4 * s * s
    assert torch.equal(raw.boxes, vc.boxes) and torch.equal(raw.instance, vc.instance)
    assert torch.equal(stage(tiny_imap, big), feats)


def test_policy_defaults_and_bad_crop():
    assert EmbedStage(MeanColour()).levels == 1  # the paper's one crop
    assert EmbedStage(MeanColour(), views="topk").levels == 3  # OpenMask3D's
    assert EmbedStage(MeanColour(), views="topk", levels=2).levels == 2
    stage = EmbedStage(MeanColour())
    assert (stage.crop, stage.vis_threshold, stage.sam) == ("mask_box", 0.3, None)
    with pytest.raises(InputError, match="crop must be"):
        EmbedStage(MeanColour(), crop="box")
    with pytest.raises(InputError, match="vis_threshold"):
        EmbedStage(MeanColour(), vis_threshold=-0.1)


def test_config_composes_both_policies():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    enc = ["embed=clip", "embed.encoder.model=ViT-B-32", "embed.encoder.pretrained=null"]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        best = compose(config_name="config", overrides=enc)
        topk = compose(config_name="config", overrides=[*enc, "embed.views=topk"])
        masked = compose(config_name="config", overrides=[*enc, "embed.crop=mask_box_masked"])
    assert best.embed.crop == "mask_box" and best.embed.levels is None
    assert topk.embed.vis_threshold == 0.3 and topk.embed.sam.checkpoint is None
    assert masked.embed.crop == "mask_box_masked"
    stage = instantiate(topk.embed)
    assert stage.views == "topk" and stage.levels == 3 and stage.sam is None
    assert (stage.top_k, stage.expand) == (5, 0.1)


class _GTSegmenter:
    """The frame's GT instances as masks (dense GT index + 1); counts calls and prepares."""

    def __init__(self, ids):
        self.ids, self.calls, self.prepared = ids, [], 0

    def prepare(self, scene):
        self.prepared += 1

    def __call__(self, frame):
        from ovmap.data.types import Masks2D

        self.calls.append(frame.index)
        dense = torch.searchsorted(self.ids, frame.instance_ids) + 1
        dense[frame.instance_ids == 0] = 0
        return Masks2D(dense.to(torch.int32), torch.ones(len(self.ids)))


def test_best_mask_box_end_to_end_with_open_clip(b32, tiny, tiny_imap):
    scene, _, ids = tiny
    imap = tiny_imap
    imap.best_label = torch.arange(1, imap.num_instances + 1)
    seg = _GTSegmenter(ids)
    stage = EmbedStage(b32, views="best", batch_size=8)  # crop=mask_box
    feats = stage(imap, scene, seg)
    assert seg.prepared == 1 and sorted(seg.calls) == sorted(set(imap.best_view.tolist()))
    assert feats.shape == (imap.num_instances, 512)
    torch.testing.assert_close(feats.norm(dim=1), torch.ones(imap.num_instances))
    vc = stage.crops(imap, scene, _GTSegmenter(ids))
    want = torch.nn.functional.normalize(stage.encode_crops(vc.crops), dim=-1)
    torch.testing.assert_close(feats[vc.instance], want, rtol=1e-5, atol=1e-6)  # one crop each
    with pytest.raises(InputError, match="needs the segmenter"):
        stage(imap, scene)
    masked = EmbedStage(b32, crop="mask_box_masked", batch_size=8)(imap, scene, seg)
    assert not torch.allclose(masked, feats)  # blanking changes what CLIP sees
    points = EmbedStage(b32, crop="points", batch_size=8)
    torch.testing.assert_close(points(imap, scene, seg), points(imap, scene))  # seg unused


def test_topk_end_to_end_with_open_clip_and_sam(b32, tiny, tiny_imap):
    from test_embed_topk import FakePredictor

    from ovmap.embed.remask import PointPromptMasker

    scene, _, _ = tiny
    fake = FakePredictor()  # its scores cycle over 3 calls: 3 rounds give each view the same
    sam = PointPromptMasker(fake, rounds=3, points=5)
    stage = EmbedStage(b32, views="topk", top_k=1, batch_size=32, sam=sam)
    feats = stage(tiny_imap, scene)
    assert feats.shape == (tiny_imap.num_instances, 512) and len(fake.prompts) > 0
    torch.testing.assert_close(feats.norm(dim=1), torch.ones(tiny_imap.num_instances))
    vc = stage.crops(tiny_imap, scene)
    assert set(vc.level.tolist()) == {0, 1, 2}
    # the feature is the renormalised mean of the crops' normalised features (OpenMask3D's mean)
    each = torch.nn.functional.normalize(stage.encode_crops(vc.crops), dim=-1)
    for i in range(tiny_imap.num_instances):
        mean = each[vc.instance == i].mean(0)
        torch.testing.assert_close(feats[i], mean / mean.norm(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(stage(tiny_imap, scene), feats, rtol=0, atol=0)


def test_topk_with_a_tiny_random_sam_is_reproducible(b32, tiny_sam):
    from test_embed_topk import _two_instance_scene

    from ovmap.data.types import Scene
    from ovmap.embed.remask import PointPromptMasker

    imap, frames = _two_instance_scene(2)
    scene = Scene("two", imap.points, imap.colors, None, frames)
    stage = EmbedStage(b32, views="topk", top_k=1, sam=PointPromptMasker(tiny_sam, 2, 5, seed=3))
    feats = stage(imap, scene)
    assert feats.shape == (2, 512)
    torch.testing.assert_close(stage(imap, scene), feats, rtol=0, atol=0)
