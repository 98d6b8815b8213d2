"""MaskClustering's features (``embed.views=masks``): each object's representative 2D masks,
cut at 3 levels, padded to white squares, their CLIP features averaged.

The crops are checked pixel by pixel on a hand-made image against boxes worked out by hand
from the spec of ``semantics/get_open-voc_features.py`` (PKU-EPIC/MaskClustering); the feature
against an oracle written from the same spec with numpy and PIL (its box arithmetic, slicing,
``Image.new`` + ``paste`` and the open_clip transform), run through a tiny random-weight
open_clip model: fidelity to the release's procedure as the spec states it, not a run of it.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from PIL import Image

from ovmap.data.types import Frame, ListFrameSource, Masks2D, Scene
from ovmap.embed.clip import ClipEncoder, OpenClipEncoder
from ovmap.embed.stage import EmbedStage
from ovmap.embed.views import mask_view_crops, white_square
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.segment2d.base import Segmenter


class FixedSegmenter(Segmenter):
    """Each frame's masks from a list of label images; counts calls and prepares."""

    name = "fixed"

    def __init__(self, labels: list[torch.Tensor]):
        self.labels = labels
        self.calls: list[int] = []
        self.prepared = 0

    def prepare(self, scene) -> None:
        self.prepared += 1

    def __call__(self, frame: Frame) -> Masks2D:
        self.calls.append(frame.index)
        lab = self.labels[frame.index].to(torch.int32)
        return Masks2D(lab, torch.ones(max(int(lab.max()), 1)))

    def cache_key(self) -> str:
        return "fixed()"


def _frame(rgb: torch.Tensor, index: int) -> Frame:
    h, w = rgb.shape[:2]
    K = torch.tensor([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    return Frame(rgb, torch.full((h, w), 2.0), K, torch.eye(4), index=index)


def _map(reps, k: int | None = None) -> InstanceMap:
    k = len(reps) if k is None else k
    return InstanceMap(
        "hand",
        torch.zeros((k, 3)),
        torch.zeros((k, 3), dtype=torch.uint8),
        torch.arange(k),
        torch.ones(k),
        provenance={"pipeline": "maskclustering", "representative_masks": reps},
    )


def _hand_image():
    """A 20×24 image of distinct pixels and its masks: 1 = an L (rows 3..14, cols 2..17);
    2 = a band down the right edge (rows 0..19, cols 20..23); 3 = one column (rows 5..8 of
    col 0); 4 is absent."""
    rgb = torch.arange(20 * 24 * 3, dtype=torch.int64).reshape(20, 24, 3) % 251
    rgb = rgb.to(torch.uint8)
    lab = torch.zeros((20, 24), dtype=torch.int32)
    lab[3:15, 2:5] = 1  # the L's upright
    lab[12:15, 2:18] = 1  # its foot
    lab[:, 20:24] = 2
    lab[5:9, 0] = 3
    return rgb, lab


def _expected_square(rgb, x0, y0, x1, y1):
    """The hand-made reference: rgb[y0:y1, x0:x1] centred on a white square, pixel by pixel."""
    h, w = y1 - y0, x1 - x0
    side = max(h, w, 1)
    out = [[[255, 255, 255] for _ in range(side)] for _ in range(side)]
    oy, ox = (side - h) // 2, (side - w) // 2
    for r in range(h):
        for c in range(w):
            out[oy + r][ox + c] = rgb[y0 + r, x0 + c].tolist()
    return torch.tensor(out, dtype=torch.uint8).reshape(side, side, 3)


def test_crop_boxes_white_padding_and_the_excluded_last_row_and_column(caplog):
    rgb, lab = _hand_image()
    frames = ListFrameSource([_frame(rgb, 0)])
    imap = _map([[[0, 1, 0.9], [0, 2, 0.5]], [[0, 3, 0.8], [0, 4, 0.7]]])
    with caplog.at_level(logging.WARNING, logger="ovmap.embed.views"):
        vc = mask_view_crops(imap, frames, FixedSegmenter([lab]))
    assert "1 of 4 representative masks cover no pixel" in caplog.text  # id 4: skipped
    assert vc.instance.tolist() == [0] * 6 + [1] * 3
    assert vc.mask.tolist() == [1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert vc.level.tolist() == [0, 1, 2] * 3 and vc.frame.tolist() == [0] * 9
    assert vc.boxes.tolist() == [
        # mask 1: left 2, top 3, right 17, bottom 14; expansion int(15·0.1)·l, int(11·0.1)·l
        [2, 3, 17, 14],
        [1, 2, 18, 15],
        [0, 1, 19, 16],
        # mask 2: int(3·0.1) = 0 columns, int(19·0.1) = 1 row a level, clipped to the image
        [20, 0, 23, 19],
        [20, 0, 23, 20],
        [20, 0, 23, 20],
        # mask 3: one column: left == right, an empty slice at every level
        [0, 5, 0, 8],
        [0, 5, 0, 8],
        [0, 5, 0, 8],
    ]
    for crop, box in zip(vc.crops, vc.boxes.tolist()):
        assert torch.equal(crop, _expected_square(rgb, *box))
    # level 0 of mask 1 leaves out the mask's last row (14) and column (17): 11 rows × 15 cols
    # of rgb[3:14, 2:17], rows 2..12 of a white 15 × 15 square
    c0 = vc.crops[0]
    assert c0.shape == (15, 15, 3) and torch.equal(c0[2:13], rgb[3:14, 2:17])
    assert (c0[:2] == 255).all() and (c0[13:] == 255).all()
    assert not (rgb[14, 2:17] == 255).all()  # so the white rows are padding, not the image
    # mask 2's level 0 ends a row before the image (19 rows), level 1 reaches its last row
    assert vc.crops[3].shape == (19, 19, 3) and torch.equal(vc.crops[3][:, 8:11], rgb[0:19, 20:23])
    assert (vc.crops[3][:, :8] == 255).all() and (vc.crops[3][:, 11:] == 255).all()
    assert torch.equal(vc.crops[4][:, 8:11], rgb[0:20, 20:23])
    assert all(c.shape == (3, 3, 3) and (c == 255).all() for c in vc.crops[6:])  # all white


def test_white_square_centres_and_keeps_one_pixel_of_an_empty_crop():
    crop = torch.full((2, 5, 3), 7, dtype=torch.uint8)
    sq = white_square(crop)
    assert sq.shape == (5, 5, 3) and torch.equal(sq[1:3], crop)  # offset (5 - 2) // 2 = 1
    assert (sq[0] == 255).all() and (sq[3:] == 255).all()
    sq = white_square(torch.full((4, 1, 3), 7, dtype=torch.uint8))
    assert (sq[:, 1] == 7).all() and (sq[:, [0, 2, 3]] == 255).all()  # offset (4 - 1) // 2
    assert torch.equal(
        white_square(torch.zeros((0, 0, 3), dtype=torch.uint8)),
        torch.full((1, 1, 3), 255, dtype=torch.uint8),
    )


@pytest.fixture(scope="module")
def tiny_clip() -> OpenClipEncoder:
    """A one-layer random-weight open_clip CLIP (16 channels) with open_clip's validation
    transform (resize 224 bicubic, centre crop, OpenAI mean/std): the real code path, fast."""
    import open_clip

    torch.manual_seed(0)
    net = open_clip.CLIP(
        embed_dim=16,
        vision_cfg=dict(image_size=224, layers=1, width=32, head_width=16, patch_size=32),
        text_cfg=dict(context_length=77, vocab_size=49408, width=32, heads=2, layers=1),
    )
    transform = open_clip.image_transform(224, is_train=False)
    return OpenClipEncoder(net, transform, open_clip.get_tokenizer("ViT-B-32"), "cpu")


def _oracle_mask_feature(enc: ClipEncoder, rgb: np.ndarray, labels: np.ndarray, mask_id):
    """A mask's feature as the spec describes the release's: numpy box, half-open slices,
    PIL white square, the encoder's preprocess, per-crop L2 norm, mean of the 3 (not
    renormalised)."""
    rows, cols = np.where(labels == mask_id)
    top, bottom, left, right = rows.min(), rows.max(), cols.min(), cols.max()
    h, w = labels.shape
    inputs = []
    for level in range(3):
        dx, dy = int((right - left) * 0.1) * level, int((bottom - top) * 0.1) * level
        x0, y0 = max(0, left - dx), max(0, top - dy)
        x1, y1 = min(w, right + dx), min(h, bottom + dy)
        img = Image.fromarray(rgb[y0:y1, x0:x1].copy())
        side = max(img.size)
        square = Image.new("RGB", (side, side), (255, 255, 255))
        square.paste(img, ((side - img.size[0]) // 2, (side - img.size[1]) // 2))
        inputs.append(enc.preprocess(torch.from_numpy(np.array(square))))
    with torch.no_grad():
        f = enc.encode_images(torch.stack(inputs)).float()
    return (f / f.norm(dim=-1, keepdim=True)).mean(0)


class PooledPixels(ClipEncoder):
    """Feature of a crop = its 2 × 2 mean-pooled colours and a direction turning with its
    size: a mask's crops point apart, so that how crops and masks are weighted shows."""

    image_size, dim, device = 2, 14, torch.device("cpu")

    def preprocess(self, crop: torch.Tensor) -> torch.Tensor:
        x = crop.permute(2, 0, 1).float().unsqueeze(0)
        pooled = torch.nn.functional.adaptive_avg_pool2d(x, 2).flatten() / 255.0
        turn = torch.tensor(crop.shape[0] / 5.0)
        return torch.cat([pooled, 4 * torch.stack([turn.cos(), turn.sin()])])

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.normalize(images.flatten(1), dim=-1)

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        raise NotImplementedError


@pytest.mark.parametrize("encoder", ["tiny_clip", "pooled"])
def test_feature_is_the_mean_over_masks_of_the_mean_crop_feature(encoder, request):
    """Two frames, masks big enough that the padded crops are shrunk as they are cut (by the
    open_clip encoder); one mask is representative of both objects (cut once); the stage's
    feature has the direction of the release's object feature (mean over masks of the mean of
    3 normalised crops)."""
    enc = request.getfixturevalue("tiny_clip") if encoder == "tiny_clip" else PooledPixels()
    gen = torch.Generator().manual_seed(1)
    r, c = torch.meshgrid(torch.arange(300), torch.arange(400), indexing="ij")
    base = torch.stack([r * 255 // 299, c * 255 // 399, (r * c) % 256], dim=-1)
    rgbs = [
        ((base + torch.randint(0, 60, (300, 400, 3), generator=gen)) % 256).to(torch.uint8)
        for _ in range(2)
    ]
    labs = [torch.zeros((300, 400), dtype=torch.int32) for _ in range(2)]
    labs[0][20:261, 30:120] = 1
    labs[0][200:261, 30:371] = 1  # an L: a 240 × 340 crop, padded to 340², shrunk to 224²
    labs[0][100:141, 150:181] = 2
    labs[1][10:60, 300:390] = 1
    reps = [[[0, 1, 0.9], [0, 2, 0.6]], [[1, 1, 0.8], [0, 2, 0.4]]]
    scene = Scene(
        "hand",
        torch.zeros((2, 3)),
        torch.zeros((2, 3), dtype=torch.uint8),
        None,
        ListFrameSource([_frame(r, i) for i, r in enumerate(rgbs)]),
    )
    imap = _map(reps)
    seg = FixedSegmenter(labs)
    stage = EmbedStage(enc, views="masks")
    assert (stage.levels, stage.expand) == (3, 0.1)
    vc = stage.crops(imap, scene, seg)
    assert seg.prepared == 1 and sorted(seg.calls) == [0, 1]  # each frame segmented once
    assert len(vc.crops) == 12
    if encoder == "tiny_clip":
        assert max(c.shape[0] for c in vc.crops) == 224  # the 340² squares were shrunk
    assert vc.instance.tolist() == [0] * 6 + [1] * 6 and vc.frame.tolist() == [0] * 9 + [1] * 3
    assert all(vc.crops[3 + lev] is vc.crops[6 + lev] for lev in range(3))  # mask 2 cut once
    feats = stage(imap, scene, seg)
    rgb_np, lab_np = [r.numpy() for r in rgbs], [lab.numpy() for lab in labs]
    for i, masks in enumerate(reps):
        each = torch.stack(
            [_oracle_mask_feature(enc, rgb_np[f], lab_np[f], m) for f, m, _ in masks]
        )
        mean = each.mean(0)
        torch.testing.assert_close(feats[i], mean / mean.norm(), rtol=1e-4, atol=1e-5)
        if encoder == "pooled":  # renormalising each mask's feature first would show
            other = torch.nn.functional.normalize(each, dim=-1).mean(0)
            assert (feats[i] - other / other.norm()).abs().max() > 1e-3


def test_views_masks_needs_the_maskclustering_provenance_and_the_segmenter(tiny_clip):
    rgb, lab = _hand_image()
    scene = Scene(
        "hand",
        torch.zeros((2, 3)),
        torch.zeros((2, 3), dtype=torch.uint8),
        None,
        ListFrameSource([_frame(rgb, 0)]),
    )
    bare = InstanceMap(
        "bare",
        torch.zeros((2, 3)),
        torch.zeros((2, 3), dtype=torch.uint8),
        torch.arange(2),
        torch.ones(2),
        provenance={"pipeline": "ovmap"},
    )
    stage = EmbedStage(tiny_clip, views="masks")
    with pytest.raises(InputError, match=r"needs a map of pipeline=maskclustering.*pipeline=ovmap"):
        stage(bare, scene, FixedSegmenter([lab]))
    with pytest.raises(InputError, match="needs the segmenter"):
        stage(_map([[[0, 1, 0.9]]]), scene)
    with pytest.raises(InputError, match="one list per instance"):
        stage(_map([[[0, 1, 0.9]]], k=2), scene, FixedSegmenter([lab]))
    with pytest.raises(InputError, match="frame 3"):
        stage(_map([[[3, 1, 0.9]]]), scene, FixedSegmenter([lab]))
    with pytest.raises(InputError, match="masks"):
        EmbedStage(tiny_clip, views="mask")


def test_maskclustering_map_then_views_masks_end_to_end(tiny_clip, caplog):
    """experiment=baseline_maskclustering on the tiny synthetic scene, then embed.views=masks:
    every object with representative masks gets a unit feature, with no warning."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from ovmap.config import CONF_DIR, register_configs
    from ovmap.synthetic import make_synthetic_scene

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config",
            [
                "dataset.preset=tiny",
                "experiment=baseline_maskclustering",
                "embed=clip",
                "embed.views=masks",
            ],
        )
    assert cfg.embed.views == "masks" and cfg.embed.levels is None
    assert (cfg.embed.encoder.model, cfg.embed.encoder.pretrained) == (
        "ViT-H-14",
        "laion2b_s32b_b79k",
    )
    scene = make_synthetic_scene("tiny", seed=0)
    seg = instantiate(cfg.segmenter)
    imap = instantiate(cfg.pipeline).run(scene, seg)
    reps = imap.provenance["representative_masks"]
    assert imap.num_instances >= 3 and len(reps) == imap.num_instances
    stage = EmbedStage(tiny_clip, views=cfg.embed.views, batch_size=cfg.embed.batch_size)
    with caplog.at_level(logging.WARNING):
        feats = stage(imap, scene, seg)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    has = torch.tensor([len(r) > 0 for r in reps])
    assert has.all()
    torch.testing.assert_close(feats.norm(dim=1)[has], torch.ones(int(has.sum())))
