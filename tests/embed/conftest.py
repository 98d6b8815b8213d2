"""Shared fixtures of the embed tests: the tiny synthetic scene with a GT instance map."""

from __future__ import annotations

import pytest
import torch

from ovmap.data.types import ListFrameSource, Scene
from ovmap.map import InstanceMap
from ovmap.synthetic.dataset import make_synthetic_scene


@pytest.fixture(scope="session")
def tiny():
    """(scene whose frames are held in memory, GT pixel counts (K, T), GT ids (K,))."""
    scene = make_synthetic_scene("tiny", seed=0)
    frames = [scene.frames[i] for i in range(len(scene.frames))]
    ids = torch.unique(scene.gt.instance_ids)
    counts = torch.tensor(
        [[int((f.instance_ids == g).sum()) for f in frames] for g in ids.tolist()]
    )
    held = Scene(
        scene.name, scene.points, scene.colors, scene.faces, ListFrameSource(frames), scene.gt
    )
    return held, counts, ids


@pytest.fixture
def tiny_imap(tiny):
    """GT instance map: point_instance = dense index of the GT id, best view = the frame with
    most GT pixels of the object."""
    scene, counts, ids = tiny
    return InstanceMap(
        scene.name,
        scene.points,
        scene.colors,
        torch.searchsorted(ids, scene.gt.instance_ids),
        torch.ones(len(ids)),
        best_view=counts.argmax(1),
    )


@pytest.fixture(scope="session")
def tiny_sam():
    """segment-anything's ``SamPredictor`` on a tiny random-weight SAM (16-channel one-block
    image encoder, 32-channel prompt encoder and decoder): the real code path, fast on a CPU."""
    from functools import partial

    from segment_anything import SamPredictor
    from segment_anything.modeling import (
        ImageEncoderViT,
        MaskDecoder,
        PromptEncoder,
        Sam,
        TwoWayTransformer,
    )

    torch.manual_seed(0)
    dim = 32
    sam = Sam(
        image_encoder=ImageEncoderViT(
            depth=1,
            embed_dim=16,
            img_size=1024,
            mlp_ratio=2,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=1,
            patch_size=16,
            qkv_bias=True,
            global_attn_indexes=[0],
            window_size=14,
            out_chans=dim,
        ),
        prompt_encoder=PromptEncoder(
            embed_dim=dim,
            image_embedding_size=(64, 64),
            input_image_size=(1024, 1024),
            mask_in_chans=4,
        ),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=1, embedding_dim=dim, mlp_dim=64, num_heads=2),
            transformer_dim=dim,
            iou_head_depth=2,
            iou_head_hidden_dim=32,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )
    return SamPredictor(sam.eval())
