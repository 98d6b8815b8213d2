"""Loading CLIP offline (ovmap.embed.clip): random weights, local checkpoint, local cache, errors."""

from __future__ import annotations

import socket
import time

import pytest
import torch

from ovmap.embed.clip import OpenClipEncoder, load_open_clip
from ovmap.errors import InputError


@pytest.fixture(scope="module")
def b32():
    return load_open_clip("ViT-B-32", pretrained=None)


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_random_weights_encoder(b32):
    assert (b32.image_size, b32.dim) == (224, 512)
    x = b32.preprocess(torch.randint(0, 256, (37, 61, 3), dtype=torch.uint8))
    assert x.shape == (3, 224, 224) and x.dtype == torch.float32
    img = b32.encode_images(torch.stack([x, x]))
    txt = b32.encode_text(["a chair", "a red table"])
    assert img.shape == (2, 512) and txt.shape == (2, 512)
    torch.testing.assert_close(img.norm(dim=1), torch.ones(2))
    torch.testing.assert_close(txt.norm(dim=1), torch.ones(2))
    with pytest.raises(InputError, match="uint8"):
        b32.preprocess(torch.zeros((4, 4, 3)))


def test_missing_cache_fails_fast_without_network(tmp_path, no_network):
    start = time.perf_counter()
    with pytest.raises(InputError) as err:
        load_open_clip("ViT-B-32", pretrained="openai", cache_dir=str(tmp_path))
    assert time.perf_counter() - start < 5
    msg = str(err.value)
    assert "ViT-B-32" in msg and "openai" in msg and str(tmp_path) in msg
    assert "checkpoint=" in msg and "cache" in msg


def test_missing_checkpoint_and_bad_names(tmp_path):
    missing = tmp_path / "nope.bin"
    with pytest.raises(InputError, match=r"nope\.bin"):
        load_open_clip("ViT-B-32", pretrained=None, checkpoint=str(missing))
    with pytest.raises(InputError, match=r"no pretrained tag .bogus.*openai"):
        load_open_clip("ViT-B-32", pretrained="bogus")
    with pytest.raises(InputError, match="unknown open_clip model"):
        load_open_clip("ViT-Q-99", pretrained=None)


@pytest.mark.slow
def test_checkpoint_and_populated_cache_load_the_same_weights(b32, tmp_path, no_network):
    ckpt = tmp_path / "b32.bin"
    torch.save(b32.model.state_dict(), ckpt)
    text = b32.encode_text(["a lamp"])
    from_file = load_open_clip("ViT-B-32", pretrained=None, checkpoint=str(ckpt))
    torch.testing.assert_close(from_file.encode_text(["a lamp"]), text)
    # A Hugging Face cache laid out as hf_hub_download leaves it, for ViT-B-32 / laion2b_s34b_b79k.
    repo = tmp_path / "hub" / "models--laion--CLIP-ViT-B-32-laion2B-s34B-b79K"
    snap = repo / "snapshots" / ("0" * 40)
    snap.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0" * 40)
    (snap / "open_clip_pytorch_model.bin").write_bytes(ckpt.read_bytes())
    cached = load_open_clip(
        "ViT-B-32", pretrained="laion2b_s34b_b79k", cache_dir=str(tmp_path / "hub")
    )
    torch.testing.assert_close(cached.encode_text(["a lamp"]), text)


@pytest.mark.parametrize("mode", ["shortest", "longest", "squash"])
def test_shrink_keeps_the_model_input_and_bounds_the_crop(mode):
    import open_clip

    net, _, transform = open_clip.create_model_and_transforms(
        "ViT-B-32", pretrained=None, image_resize_mode=mode
    )
    enc = OpenClipEncoder(net, transform, open_clip.get_tokenizer("ViT-B-32"), "cpu")
    s = enc.image_size
    g = torch.Generator().manual_seed(0)
    for h, w in [(968, 1296), (300, 500), (240, 230), (100, 800), (800, 90), (50, 60)]:
        crop = torch.randint(0, 256, (h, w, 3), dtype=torch.uint8, generator=g)
        small = enc.shrink(crop)
        assert small.dtype == torch.uint8 and small.shape[2] == 3
        if h * w > s * s:
            assert small.shape[:2] == (s, s), (mode, h, w)
        else:
            assert small is crop  # small crops are kept as they are
        assert torch.equal(enc.preprocess(small), enc.preprocess(crop)), (mode, h, w)
