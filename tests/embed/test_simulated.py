"""The simulated open-vocabulary encoder (``embed=simulated``): its text rule, its crop model,
the ground truth it is handed, and the embed stage running it. These check the encoder against
its documented model (consistency); what the semantic wiring gives end to end is
``tests/test_simulated_semantics.py``."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from eval.benchmarks import get_benchmark
from ovmap.data.types import ListFrameSource
from ovmap.embed.simulated import PAD_CODE, GroundTruthFrames, SimulatedEncoder
from ovmap.embed.stage import EmbedStage
from ovmap.errors import InputError
from ovmap.semantic import classify_instances, prompts


def code_crop(ids: torch.Tensor) -> torch.Tensor:
    """(h, w) int64 ids → (h, w, 3) uint8 code crop."""
    return torch.stack([ids & 255, (ids >> 8) & 255, (ids >> 16) & 255], -1).to(torch.uint8)


def cos(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.double(), b.double(), dim=0))


@pytest.fixture(scope="module")
def enc():
    return SimulatedEncoder(noise=0.0)


def test_every_benchmark_prompt_names_its_own_class(enc):
    names = get_benchmark("scannet200").class_names
    assert [enc.class_name(p) for p in prompts(names)] == list(names)
    assert enc.class_name("Where is the trash can?") == "trash can"
    assert enc.class_name("a water purifier") == "a water purifier"  # no class: the text


def test_text_similarity_follows_the_head_rule(enc):
    names = ["chair", "office chair", "armchair", "table", "coffee table", "book", "books"]
    names += ["bed", "lamp"]
    t = dict(zip(names, enc.encode_text(names)))
    for a, b in [
        ("chair", "office chair"),
        ("chair", "armchair"),
        ("office chair", "armchair"),
        ("table", "coffee table"),
        ("book", "books"),
    ]:
        assert 0.35 < cos(t[a], t[b]) < 0.65, (a, b)  # related = 0.5, ± the random cross terms
    for a, b in [("chair", "bed"), ("table", "lamp"), ("book", "chair")]:
        assert abs(cos(t[a], t[b])) < 0.2, (a, b)
    assert torch.allclose(t["chair"].norm(), torch.tensor(1.0))


def test_a_clean_crop_gives_its_class_text_and_shares_mix(enc):
    chair, table = 2 * 1000 + 1, 4 * 1000 + 2  # ScanNet200 ids 2 (chair), 4 (table)
    text = enc.encode_text(["a chair in a scene", "a table in a scene"])
    pure = enc.encode_images(enc.preprocess(code_crop(torch.full((40, 40), chair)))[None])[0]
    assert cos(pure, text[0]) == pytest.approx(1.0, abs=1e-6)
    ids = torch.full((40, 40), chair)
    ids[:10] = table  # a quarter of the crop
    mixed = enc.crop_feature(code_crop(ids))
    want = 0.75 * enc.text_vector("chair") + 0.25 * enc.text_vector("table")
    assert torch.allclose(mixed, want, atol=1e-9)
    # masked-out (black, 0) pixels add no class; white padding is not part of the crop
    ids[30:] = 0
    black = enc.crop_feature(code_crop(ids))
    padded = torch.full((60, 60), PAD_CODE)
    padded[10:50, 10:50] = ids
    assert torch.allclose(enc.crop_feature(code_crop(padded)), black, atol=1e-12)
    assert cos(black, 0.5 * enc.text_vector("chair") + 0.25 * enc.text_vector("table")) == (
        pytest.approx(1.0, abs=1e-9)
    )


def test_noise_grows_for_small_and_cluttered_crops_and_is_deterministic():
    enc = SimulatedEncoder(noise=0.1)
    chair = 2 * 1000 + 1
    want = enc.text_vector("chair")

    def mean_cos(make, n=24):
        return sum(cos(enc.crop_feature(code_crop(make(i))), want) for i in range(n)) / n

    def big(i):  # 64 x 64 of chair, a different crop shape per draw
        return torch.full((64, 64 + i), chair)

    def small(i):  # 8 x 8 of chair, nothing else annotated
        ids = torch.zeros((8, 8 + i), dtype=torch.int64)
        ids[:, :8] = chair
        return ids

    def cluttered(i):  # 64 x 64, a third of it another object
        ids = torch.full((64, 64 + i), chair)
        ids[:, : (64 + i) // 3] = 6 * 1000 + 9  # a couch
        return ids

    assert mean_cos(big) > mean_cos(small) + 0.1
    assert mean_cos(big) > mean_cos(cluttered)
    crop = code_crop(small(0))
    assert torch.equal(enc.crop_feature(crop), enc.crop_feature(crop.clone()))
    other = SimulatedEncoder(noise=0.1, seed=1)
    assert not torch.allclose(other.crop_feature(crop), enc.crop_feature(crop))


def test_bad_settings_and_crops_are_refused():
    with pytest.raises(InputError, match="classes"):
        SimulatedEncoder(classes="coco")
    with pytest.raises(InputError, match="noise"):
        SimulatedEncoder(noise=-1)
    with pytest.raises(InputError, match="related"):
        SimulatedEncoder(related=1.0)
    with pytest.raises(InputError, match="uint8"):
        SimulatedEncoder().preprocess(torch.zeros(4, 4, 3))


def test_code_frames_carry_the_rendered_ids_or_the_nearest_gt_point(tiny):
    scene, _, _ = tiny
    frames = GroundTruthFrames(scene)
    f = scene.frames[3]
    code = frames[3].rgb.to(torch.int64)
    ids = code[..., 0] | (code[..., 1] << 8) | (code[..., 2] << 16)
    assert torch.equal(ids, f.instance_ids)
    assert frames.real_frame(frames[3]).rgb.data_ptr() != frames[3].rgb.data_ptr()
    # without the renderer's ids: each depth pixel takes the nearest GT point's id
    bare = [dataclasses.replace(scene.frames[i], instance_ids=None) for i in range(4)]
    plain = dataclasses.replace(scene, frames=ListFrameSource(bare))
    near = GroundTruthFrames(plain).instance_image(bare[3])
    seen = f.depth > 0
    agree = (near[seen] == f.instance_ids[seen]).double().mean()
    assert agree > 0.9
    with pytest.raises(InputError, match="no instance_ids and the scene has no per-point gt"):
        GroundTruthFrames(dataclasses.replace(plain, gt=None))[0]


def test_embed_stage_labels_a_gt_map_with_its_classes(tiny, tiny_imap):
    scene, _, ids = tiny
    stage = EmbedStage(SimulatedEncoder(noise=0.0), crop="points")
    feats = stage(tiny_imap, scene)
    bench = get_benchmark("scannet200")
    labels = classify_instances(feats, bench.class_names, stage.encoder)
    got = torch.tensor([bench.class_ids[i] if i >= 0 else -1 for i in labels.label_index.tolist()])
    scored = torch.tensor([i // 1000 in bench.class_ids for i in ids.tolist()])
    right = got[scored] == ids[scored] // 1000
    # a points' box holds the object and what stands around it: most boxes are the object's
    assert right.double().mean() > 0.6, right


def test_a_simulated_maps_config_gives_its_text_encoder_as_data():
    from ovmap.embed.simulated import TARGET
    from ovmap.query import text_encoder_for
    from ovmap.utils.readback import check_readback

    config = {
        "embed": {
            "_target_": "ovmap.embed.stage.EmbedStage",
            "encoder": {"_target_": TARGET, "dim": 64, "noise": 0.0, "seed": 3},
        }
    }
    check_readback(config)  # the simulated encoder may stand at embed.encoder
    enc = text_encoder_for(config)
    assert isinstance(enc, SimulatedEncoder) and (enc.dim, enc.seed) == (64, 3)
    assert torch.allclose(enc.encode_text(["chair"])[0].double(), enc.text_vector("chair"))
    config["embed"]["encoder"]["noise"] = {"_target_": "os.system"}
    with pytest.raises(InputError):
        check_readback(config)
    config["embed"]["encoder"]["noise"] = "0.1"
    with pytest.raises(InputError, match="noise must be a float"):
        text_encoder_for(config)
