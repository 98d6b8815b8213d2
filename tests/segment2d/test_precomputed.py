"""Tests of the precomputed-mask segmenter: PNG/JSON round trip, ordering, filtering, errors."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
from PIL import Image

from ovmap.data.types import Frame, ListFrameSource, Masks2D, Scene
from ovmap.errors import InputError
from ovmap.segment2d import PrecomputedSegmenter, Segmenter, read_masks2d, write_masks2d

H, W = 6, 8


def make_frame(name: str = "000010", h: int = H, w: int = W) -> Frame:
    return Frame(
        rgb=torch.zeros(h, w, 3, dtype=torch.uint8),
        depth=torch.ones(h, w),
        K=torch.eye(3),
        cam_to_world=torch.eye(4),
        index=1,
        name=name,
    )


def make_scene(name: str = "scene0", meta: dict | None = None) -> Scene:
    return Scene(
        name=name,
        points=torch.zeros(1, 3),
        colors=torch.zeros(1, 3, dtype=torch.uint8),
        faces=None,
        frames=ListFrameSource([make_frame()]),
        meta=meta or {},
    )


def make_labels() -> torch.Tensor:
    """Three masks: id 1 top-left, id 2 top-right, id 3 bottom row; a background gap."""
    labels = torch.zeros(H, W, dtype=torch.int32)
    labels[:3, :3] = 1
    labels[:3, 4:] = 2
    labels[5, :] = 3
    return labels


def prepared(tmp_path, **kwargs) -> tuple[PrecomputedSegmenter, object]:
    seg = PrecomputedSegmenter(root=str(tmp_path), **kwargs)
    folder = tmp_path / "scene0" / "masks2d"
    folder.mkdir(parents=True, exist_ok=True)
    return seg, folder


def test_round_trip_reorders_by_descending_score_and_keeps_pixels(tmp_path):
    seg, folder = prepared(tmp_path)
    labels = make_labels()
    scores = torch.tensor([0.5, 0.875, 0.75])
    png = write_masks2d(folder, "000010", Masks2D(labels, scores))
    assert png == folder / "000010.png"
    with Image.open(png) as image:
        assert image.mode.startswith("I;16")
    # The raw reader keeps the file's numbering exactly.
    raw = read_masks2d(folder, "000010")
    assert torch.equal(raw.labels, labels) and torch.equal(raw.scores, scores)

    assert isinstance(seg, Segmenter)
    seg.prepare(make_scene())
    out = seg(make_frame())
    assert out.scores.tolist() == [0.875, 0.75, 0.5]
    # Naive check: every pixel's mask has the same score before and after.
    for r in range(H):
        for c in range(W):
            old, new = int(labels[r, c]), int(out.labels[r, c])
            assert (old == 0) == (new == 0)
            if old:
                assert float(out.scores[new - 1]) == float(scores[old - 1])
    assert out.labels.dtype == torch.int32 and out.labels.shape == (H, W)


def test_min_score_drops_and_relabels(tmp_path):
    seg, folder = prepared(tmp_path, min_score=0.6)
    labels = make_labels()
    write_masks2d(folder, "000010", Masks2D(labels, torch.tensor([0.5, 0.875, 0.75])))
    seg.prepare(make_scene())
    out = seg(make_frame())
    expected = torch.zeros(H, W, dtype=torch.int32)
    expected[:3, 4:] = 1
    expected[5, :] = 2
    assert torch.equal(out.labels, expected) and out.scores.tolist() == [0.875, 0.75]


def test_no_score_file_scores_one_and_8bit_png(tmp_path):
    seg, folder = prepared(tmp_path)
    Image.fromarray(make_labels().numpy().astype(np.uint8), mode="L").save(folder / "000010.png")
    seg.prepare(make_scene())
    out = seg(make_frame())
    assert out.scores.tolist() == [1.0, 1.0, 1.0]
    assert torch.equal(out.labels, make_labels())  # ties keep the file's order


def test_root_none_uses_scene_meta_root(tmp_path):
    write_masks2d(
        tmp_path / "my_scene" / "cropformer", "000010", Masks2D(make_labels(), torch.ones(3))
    )
    seg = PrecomputedSegmenter(folder="cropformer")
    seg.prepare(make_scene(meta={"root": str(tmp_path / "my_scene")}))
    assert seg(make_frame()).num_masks == 3
    with pytest.raises(InputError, match=r"scene.meta\['root'\]"):
        PrecomputedSegmenter().prepare(make_scene())


def test_missing_folder_explains_layout(tmp_path):
    seg = PrecomputedSegmenter(root=str(tmp_path))
    with pytest.raises(InputError, match=r"scene0.*masks2d/<frame stem>.png") as info:
        seg.prepare(make_scene())
    assert str(tmp_path / "scene0" / "masks2d") in str(info.value)


def test_call_before_prepare_is_an_error():
    with pytest.raises(InputError, match=r"prepare\(scene\)"):
        PrecomputedSegmenter(root="/nowhere")(make_frame())


def test_missing_png_names_the_frame(tmp_path):
    seg, _ = prepared(tmp_path)
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000020\.png.*frame 000020"):
        seg(make_frame("000020"))


def test_size_mismatch_names_both_sizes(tmp_path):
    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000010\.png.*6×8.*12×16"):
        seg(make_frame(h=12, w=16))


def test_more_ids_than_scores(tmp_path):
    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    (folder / "000010.json").write_text(json.dumps({"scores": [0.9, 0.8]}))
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000010\.json.*ids up to 3.*only 2 scores"):
        seg(make_frame())


@pytest.mark.parametrize("text", ["{not json", "[1, 2, 3]", '{"scores": [1, "a", 2]}', '{"s": []}'])
def test_malformed_score_file(tmp_path, text):
    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    (folder / "000010.json").write_text(text)
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000010\.json.*scores"):
        seg(make_frame())


def test_colour_png_is_an_error(tmp_path):
    seg, folder = prepared(tmp_path)
    Image.fromarray(np.zeros((H, W, 3), dtype=np.uint8)).save(folder / "000010.png")
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000010\.png.*single-channel.*'RGB'"):
        seg(make_frame())


def test_unreadable_png_is_an_error(tmp_path):
    seg, folder = prepared(tmp_path)
    (folder / "000010.png").write_bytes(b"not a png")
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"000010\.png: not a readable PNG"):
        seg(make_frame())


def test_cache_key_changes_with_every_parameter():
    keys = {
        PrecomputedSegmenter().cache_key(),
        PrecomputedSegmenter(root="/a").cache_key(),
        PrecomputedSegmenter(folder="other").cache_key(),
        PrecomputedSegmenter(min_score=0.7).cache_key(),
    }
    assert len(keys) == 4
    assert PrecomputedSegmenter(root="/a").cache_key().startswith("precomputed(")


def test_bad_parameters():
    with pytest.raises(InputError, match="folder"):
        PrecomputedSegmenter(folder="/abs")
    with pytest.raises(InputError, match="min_score"):
        PrecomputedSegmenter(min_score=float("nan"))


def test_border_rule_of_the_released_code(tmp_path):
    labels = torch.zeros(50, 100, dtype=torch.int32)
    labels[0:1, 10:40] = 1  # inside the 1-row top band (int(0.02 * 50) = 1): dropped
    labels[20:30, 20:30] = 2  # in the middle: kept
    write_masks2d(tmp_path / "s" / "masks2d", "000000", Masks2D(labels, torch.tensor([0.9, 0.8])))
    frame = Frame(
        torch.zeros(50, 100, 3, dtype=torch.uint8),
        torch.ones(50, 100),
        torch.eye(3),
        torch.eye(4),
        0,
    )
    scene = Scene(
        "s", torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.uint8), None, ListFrameSource([frame])
    )
    off = PrecomputedSegmenter(root=str(tmp_path))
    off.prepare(scene)
    assert off(frame).num_masks == 2
    on = PrecomputedSegmenter(root=str(tmp_path), border_frac=0.02)
    on.prepare(scene)
    out = on(frame)
    assert out.num_masks == 1 and bool((out.labels[20:30, 20:30] == 1).all())
    assert on.cache_key() != off.cache_key()


def test_more_scores_than_ids_names_the_score_file_and_the_numbers(tmp_path):
    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    (folder / "000010.json").write_text(json.dumps({"scores": [0.9] * 7}))
    seg.prepare(make_scene())
    with pytest.raises(InputError) as info:
        seg(make_frame())
    message = str(info.value)
    assert str(folder / "000010.json") in message
    assert "7 scores but the mask image 000010.png uses ids only up to 3" in message
    assert "scores 4..7 have no mask" in message
    (folder / "000010.json").write_text(json.dumps({"scores": [0.9] * 4}))
    with pytest.raises(InputError, match=r"000010\.json: .*score 4 has no mask"):
        read_masks2d(folder, "000010")


def test_as_many_scores_as_ids_is_fine_and_integers_count_as_scores(tmp_path):
    _, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    (folder / "000010.json").write_text('{"scores": [0, 1, 0.5]}')
    assert read_masks2d(folder, "000010").scores.tolist() == [0.0, 1.0, 0.5]


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ('{"scores": [0.5, -0.25, 0.5]}', r"scores\[1\] \(mask id 2\) is -0\.25"),
        ('{"scores": [0.5, 0.5, 1.5]}', r"scores\[2\] \(mask id 3\) is 1\.5"),
        ('{"scores": [NaN, 0.5, 0.5]}', r"scores\[0\] \(mask id 1\) is nan"),
        ('{"scores": [0.5, Infinity, 0.5]}', r"scores\[1\] \(mask id 2\) is inf"),
        ('{"scores": [0.5, 0.5, -Infinity]}', r"scores\[2\] \(mask id 3\) is -inf"),
        ('{"scores": [0.5, true, 0.5]}', r"scores\[1\] \(mask id 2\) is True"),
        ('{"scores": [0.5, 0.5, 1e400]}', r"scores\[2\] \(mask id 3\) is inf"),
    ],
)
def test_score_outside_zero_one_names_the_file_and_the_first_bad_score(tmp_path, text, where):
    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.ones(3)))
    (folder / "000010.json").write_text(text)
    seg.prepare(make_scene())
    with pytest.raises(InputError, match=r"numbers in \[0, 1\]; " + where) as info:
        seg(make_frame())
    assert str(folder / "000010.json") in str(info.value)


def test_writer_drops_trailing_ids_without_pixels_and_the_reader_accepts_it(tmp_path):
    binary = torch.zeros(3, H, W, dtype=torch.bool)
    binary[0, :3] = True
    binary[1, 3:] = True
    binary[2, :2] = True  # inside mask 0 and lower-scored: painted over, no pixel left
    masks = Masks2D.from_binary(binary, torch.tensor([0.875, 0.75, 0.5]))
    assert masks.num_masks == 3 and int(masks.labels.max()) == 2
    write_masks2d(tmp_path, "000010", masks)
    assert json.loads((tmp_path / "000010.json").read_text()) == {"scores": [0.875, 0.75]}
    back = read_masks2d(tmp_path, "000010")
    assert torch.equal(back.labels, masks.labels) and back.scores.tolist() == [0.875, 0.75]


def test_writer_keeps_inner_ids_without_pixels(tmp_path):
    labels = make_labels()
    labels[labels == 2] = 0  # id 2 has no pixel but id 3 does: its score stays
    write_masks2d(tmp_path, "000010", Masks2D(labels, torch.tensor([0.5, 0.25, 0.75])))
    assert read_masks2d(tmp_path, "000010").scores.tolist() == [0.5, 0.25, 0.75]


def test_writer_refuses_scores_the_reader_would_refuse(tmp_path):
    labels = make_labels()
    for bad in (1.25, -0.5, float("nan"), float("inf")):
        with pytest.raises(InputError, match=r"scores\[1\] \(mask id 2\) of frame 000010"):
            write_masks2d(tmp_path, "000010", Masks2D(labels, torch.tensor([0.5, bad, 0.5])))
    assert list(tmp_path.iterdir()) == []  # nothing written
    # A bad score of an id with no pixel is not stored, so it does not matter.
    write_masks2d(tmp_path, "000010", Masks2D(labels, torch.tensor([0.5, 0.5, 0.5, 7.0])))
    assert read_masks2d(tmp_path, "000010").num_masks == 3


def test_frames_without_score_files_warn_once_per_scene(tmp_path, caplog):
    seg, folder = prepared(tmp_path)
    for name in ("000010", "000020"):
        Image.fromarray(make_labels().numpy().astype(np.uint8), mode="L").save(
            folder / f"{name}.png"
        )
    write_masks2d(folder, "000030", Masks2D(make_labels(), torch.ones(3)))  # has its JSON
    logger = "ovmap.segment2d.precomputed"
    with caplog.at_level(logging.WARNING, logger=logger):
        for _ in range(2):  # two scenes (the same one prepared twice)
            seg.prepare(make_scene())
            for name in ("000030", "000010", "000020"):
                assert seg(make_frame(name)).scores.tolist() == [1.0, 1.0, 1.0]
            assert seg.frames_without_scores == 2
    records = [r for r in caplog.records if r.name == logger]
    assert len(records) == 2 and all(r.levelno == logging.WARNING for r in records)
    message = records[0].getMessage()
    assert message.startswith(f"{folder}: 000010.png has no 000010.json score file")
    assert "score 1.0" in message


def test_ascending_id_order_numbers_masks_as_the_released_get_cropformer(tmp_path):
    """The released code's ``get_cropformer`` numbers masks 0..K-1 by ascending score (its
    ``np.argsort``); ``id_order="ascending"`` gives that order (1..K here, 0 = none): the
    same pixels, the ids reversed against the default. (Consistency with our reading of the
    release; scripts/fidelity/ovmap_release.py runs the release itself.)"""
    seg, folder = prepared(tmp_path, id_order="ascending")
    labels = make_labels()
    write_masks2d(folder, "000010", Masks2D(labels, torch.tensor([0.5, 0.9, 0.7])))
    seg.prepare(make_scene())
    out = seg(make_frame())
    assert out.scores.tolist() == pytest.approx([0.5, 0.7, 0.9])
    # file id 1 (0.5) -> 1, file id 3 (0.7) -> 2, file id 2 (0.9) -> 3
    expected = torch.tensor([0, 1, 3, 2], dtype=torch.int32)[labels.long()]
    assert torch.equal(out.labels, expected)
    default, _ = prepared(tmp_path)
    default.prepare(make_scene())
    base = default(make_frame())
    assert torch.equal(out.labels > 0, base.labels > 0)
    assert out.scores.flip(0).tolist() == base.scores.tolist()


def test_id_order_enters_the_cache_key_only_when_not_the_default():
    assert (
        PrecomputedSegmenter(id_order="descending").cache_key()
        == PrecomputedSegmenter().cache_key()
    )
    assert "id_order" in PrecomputedSegmenter(id_order="ascending").cache_key()
    with pytest.raises(
        InputError, match=r"segmenter\.id_order must be one of descending, ascending"
    ):
        PrecomputedSegmenter(id_order="by_area")


def test_id_ordered_wrapper_renumbers_any_source_and_keys_its_cache(tmp_path):
    from ovmap.segment2d import IdOrdered, with_id_order

    seg, folder = prepared(tmp_path)
    write_masks2d(folder, "000010", Masks2D(make_labels(), torch.tensor([0.5, 0.9, 0.7])))
    assert with_id_order(seg, "descending") is seg
    wrapped = with_id_order(seg, "ascending")
    assert isinstance(wrapped, IdOrdered) and wrapped.threadsafe == seg.threadsafe
    wrapped.prepare(make_scene())
    direct, _ = prepared(tmp_path, id_order="ascending")
    direct.prepare(make_scene())
    a, b = wrapped(make_frame()), direct(make_frame())
    assert torch.equal(a.labels, b.labels) and torch.equal(a.scores, b.scores)
    assert wrapped.cache_key() != seg.cache_key()
    with pytest.raises(InputError, match="id_order"):
        with_id_order(seg, "up")
