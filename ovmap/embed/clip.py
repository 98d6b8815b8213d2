"""CLIP behind a small interface, loaded from a local cache or checkpoint only (never downloaded).

``ClipEncoder`` is what the embed stage needs: ``preprocess`` (uint8 HWC crop → model input),
``encode_images`` and ``encode_text`` (both L2-normalised), ``image_size`` and ``dim``, and
optionally ``shrink`` (a large crop → a small one with the same ``preprocess`` output, so that the
crops held before encoding stay small).
``load_open_clip`` builds one from open_clip by name + pretrained tag (looked up in the local
Hugging Face / open_clip cache only), from a local checkpoint file, or with random weights.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Scene
from ovmap.errors import InputError
from ovmap.utils.device import resolve_device

log = logging.getLogger(__name__)

_HF_WEIGHTS = "open_clip_pytorch_model.bin"


class ClipEncoder(abc.ABC):
    """An image/text encoder with a shared embedding space of ``dim`` channels.

    Attributes:
        image_size: side of the square model input (pixels).
        dim: C, the embedding size.
        device: where the model runs; ``encode_*`` return tensors on it.
    """

    image_size: int
    dim: int
    device: torch.device

    @abc.abstractmethod
    def preprocess(self, crop: Tensor) -> Tensor:
        """(h, w, 3) uint8 crop → (3, image_size, image_size) float32 model input (CPU)."""

    def shrink(self, crop: Tensor) -> Tensor:
        """A (h', w', 3) uint8 crop no bigger than needed, with ``preprocess`` output equal to
        ``crop``'s. Called as crops are cut, so that held crops cost at most about
        ``image_size``² · 3 bytes each rather than a piece of a full-resolution frame.

        The default keeps the crop as it is.
        """
        return crop

    def crop_source(self, scene: Scene) -> Scene:
        """The scene whose frames' colour the embed stage cuts its crops from: ``scene`` itself
        for CLIP; the simulated encoder's paints the ground truth there
        (``ovmap.embed.simulated``). The 2D masks are always those of ``scene``'s frames: a
        source other than ``scene`` has frames with ``real_frame(frame)`` giving them back."""
        return scene

    @abc.abstractmethod
    def encode_images(self, images: Tensor) -> Tensor:
        """(B, 3, S, S) preprocessed float images → (B, C) L2-normalised float32 features."""

    @abc.abstractmethod
    def encode_text(self, texts: list[str]) -> Tensor:
        """Q prompts → (Q, C) L2-normalised float32 features."""


# Steps of an open_clip / torchvision transform from which on it stops being geometric.
_PIXEL_STEPS = ("MaybeConvertMode", "MaybeToTensor", "ToTensor", "_convert_to_rgb", "Normalize")


class OpenClipEncoder(ClipEncoder):
    """An open_clip model with its validation transform and tokenizer.

    ``shrink`` runs the transform's geometric steps (resize, centre crop or pad) on crops bigger
    than the model input, leaving an ``image_size``² crop on which they are the identity.
    """

    def __init__(self, model: torch.nn.Module, transform, tokenizer, device: str | torch.device):
        self.model = model.eval()
        self.transform = transform
        self.tokenizer = tokenizer
        self.device = torch.device(device)
        size = model.visual.image_size
        self.image_size = int(size[0] if isinstance(size, tuple | list) else size)
        self.dim = int(model.text_projection.shape[1])
        self._geometric = _geometric_steps(transform)

    def preprocess(self, crop: Tensor) -> Tensor:
        from PIL import Image

        if crop.ndim != 3 or crop.shape[2] != 3 or crop.dtype != torch.uint8:
            raise InputError(f"crop must be (h, w, 3) uint8; got {tuple(crop.shape)} {crop.dtype}")
        return self.transform(Image.fromarray(np.ascontiguousarray(crop.cpu().numpy())))

    def shrink(self, crop: Tensor) -> Tensor:
        from PIL import Image

        s = self.image_size
        if self._geometric is None or crop.shape[0] * crop.shape[1] <= s * s:
            return crop
        img = Image.fromarray(np.ascontiguousarray(crop.cpu().numpy()))
        for step in self._geometric:
            img = step(img)
        if img.size != (s, s):  # an unknown step: keep the crop as it was
            return crop
        return torch.from_numpy(np.asarray(img, dtype=np.uint8).copy())

    @torch.no_grad()
    def encode_images(self, images: Tensor) -> Tensor:
        f = self.model.encode_image(images.to(self.device, torch.float32))
        return torch.nn.functional.normalize(f.float(), dim=-1)

    @torch.no_grad()
    def encode_text(self, texts: list[str]) -> Tensor:
        tokens = self.tokenizer(list(texts)).to(self.device)
        f = self.model.encode_text(tokens)
        return torch.nn.functional.normalize(f.float(), dim=-1)


def _geometric_steps(transform) -> list | None:
    """The leading geometric steps of a ``Compose`` transform; None when there are none or
    the transform is not a ``Compose`` whose remaining steps are all known pixel steps."""
    steps = list(getattr(transform, "transforms", []))
    names = [getattr(t, "__name__", type(t).__name__) for t in steps]
    cut = next((i for i, n in enumerate(names) if n in _PIXEL_STEPS), None)
    if cut is None or cut == 0 or not all(n in _PIXEL_STEPS for n in names[cut:]):
        return None
    return steps[:cut]


def _cached_weights(cfg: dict, cache_dir: str | None) -> tuple[str | None, list[str]]:
    """The local file of a pretrained config, looked up without any network access.

    Returns ``(path or None, places looked in)``.
    """
    looked: list[str] = []
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import try_to_load_from_cache

        repo, filename = os.path.split(hub)
        filename = filename or _HF_WEIGHTS
        stem = filename.rsplit(".", 1)[0]
        names = [f"{stem}.safetensors", filename] if filename.endswith(".bin") else [filename]
        for name in names:
            found = try_to_load_from_cache(repo, name, cache_dir=cache_dir)
            looked.append(f"hf://{repo}/{name}")
            if isinstance(found, str) and Path(found).is_file():
                return found, looked
    url = cfg.get("url", "")
    if url:
        root = Path(cache_dir) if cache_dir else Path("~/.cache/clip").expanduser()
        candidate = root / os.path.basename(url)
        looked.append(str(candidate))
        if candidate.is_file():
            return str(candidate), looked
    return None, looked


def load_open_clip(
    model: str = "ViT-H-14",
    pretrained: str | None = "laion2b_s32b_b79k",
    checkpoint: str | None = None,
    cache_dir: str | None = None,
    device: str = "cpu",
) -> OpenClipEncoder:
    """Builds an open_clip encoder without touching the network.

    Args:
        model: open_clip architecture name (``ViT-H-14``, ``ViT-L-14-336``, ``ViT-B-32``).
        pretrained: pretrained tag (``laion2b_s32b_b79k``, ``openai``); its weights must already
            be in the local cache. With ``checkpoint`` it only picks the tag's preprocessing
            (mean/std, QuickGELU). None and no checkpoint: random weights (tests), with a warning.
        checkpoint: a local weights file (``open_clip_pytorch_model.bin`` / ``.safetensors`` /
            ``.pt``); takes precedence over the cache.
        cache_dir: Hugging Face hub cache (or open_clip url cache) to look in; None = the
            default (``$HF_HUB_CACHE`` / ``~/.cache/huggingface/hub``).
        device: torch device of the model (``cpu``, ``cuda``, ``cuda:<i>``, ``auto``).

    Raises:
        InputError: unknown model or tag, missing checkpoint file, or weights not in the cache
            (the message names the model, tag and places looked in, and how to provide them);
            a device that is not cpu / cuda / cuda:<i> / auto, or CUDA without a GPU.
    """
    import open_clip

    device = resolve_device(device)  # before any lookup: a wrong device fails at once
    if model not in open_clip.list_models():
        raise InputError(
            f"unknown open_clip model {model!r}; e.g. ViT-H-14, ViT-L-14-336, ViT-B-32 "
            "(open_clip.list_models() lists all)"
        )
    cfg: dict = {}
    if pretrained is not None:
        cfg = open_clip.get_pretrained_cfg(model, pretrained)
        if not cfg:
            tags = open_clip.list_pretrained_tags_by_model(model)
            raise InputError(
                f"open_clip model {model!r} has no pretrained tag {pretrained!r}; known tags: "
                f"{', '.join(tags) or 'none'}"
            )
    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        if not path.is_file():
            raise InputError(
                f"CLIP checkpoint for {model} not found (expected a local weights file)",
                path=path,
            )
        weights: str | None = str(path)
    elif pretrained is not None:
        weights, looked = _cached_weights(cfg, cache_dir)
        if weights is None:
            where = cache_dir or "the default Hugging Face cache (~/.cache/huggingface/hub)"
            raise InputError(
                f"weights of open_clip {model} / {pretrained} are not in the local cache "
                f"({where}; looked for {', '.join(looked)}). Nothing is downloaded: pass a local "
                "file with checkpoint=..., or pre-populate the cache on a machine with network "
                f"(open_clip.create_model_and_transforms({model!r}, pretrained={pretrained!r}, "
                "cache_dir=...)) and point cache_dir at it"
            )
    else:
        weights = None
        log.warning("CLIP %s built with random weights (pretrained=None, no checkpoint)", model)
    kwargs = {}
    if cfg:
        kwargs = dict(
            force_quick_gelu=bool(cfg.get("quick_gelu", False)),
            image_mean=cfg.get("mean"),
            image_std=cfg.get("std"),
            image_interpolation=cfg.get("interpolation"),
            image_resize_mode=cfg.get("resize_mode"),
        )
    with _offline():
        try:
            net, _, transform = open_clip.create_model_and_transforms(
                model, pretrained=weights, device=device, **kwargs
            )
        except (RuntimeError, KeyError, OSError) as e:
            raise InputError(f"could not load CLIP {model} weights: {e}", path=weights) from e
        tokenizer = open_clip.get_tokenizer(model)
    return OpenClipEncoder(net, transform, tokenizer, device)


@contextlib.contextmanager
def _offline():
    """Sets HF_HUB_OFFLINE / TRANSFORMERS_OFFLINE for the block (a belt: weights are resolved to
    local files before open_clip sees them) and restores the environment after."""
    keys = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update(dict.fromkeys(keys, "1"))
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
