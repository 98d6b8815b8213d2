"""Open-vocabulary queries of an instance map: which instances best match a text?

Each text is encoded by a CLIP text encoder (anything with ``encode_text(list[str]) -> (Q, C)``),
L2-normalised, and compared by cosine similarity with the map's (K, C) instance features.
Instances whose feature is zero or not finite (no view saw them) carry no evidence and are never
returned; neither are instances without points (they have no place in the scene).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from ovmap.errors import InputError

EMBED_KEYS = ("model", "pretrained", "checkpoint", "cache_dir")
"""Keys of ``config["embed"]`` that select the CLIP model (also the CLI's overrides)."""


class TextEncoder(Protocol):
    """What queries need of a CLIP model: (Q,) texts → (Q, C) features (normalised here)."""

    def encode_text(self, texts: list[str]) -> Tensor: ...


class FeatureMap(Protocol):
    """What queries read of an instance map; ``ovmap.map.InstanceMap`` is one.

    The map calls into this module (``InstanceMap.query``), so this module names the fields it
    reads rather than importing the class (no import cycle).

    Attributes:
        scene_name: the scene's id.
        points: (N, 3) float32 scene cloud, metres.
        point_instance: (N,) int64 instance of each point, -1 = none.
        features: (K, C) float32 instance features, or None.
    """

    scene_name: str
    points: Tensor
    point_instance: Tensor
    features: Tensor | None

    def instance_sizes(self) -> Tensor:
        """(K,) int64 points per instance."""
        ...


class QueryHit(NamedTuple):
    """One instance matching a query.

    Attributes:
        instance: instance id (0..K-1).
        similarity: cosine similarity of the instance's feature with the text's.
        point_idx: (M,) int64 indices of the instance's points in ``imap.points``.
        centroid: (3,) float32 mean of those points, metres.
        bbox_min: (3,) float32 axis-aligned box corner (minimum).
        bbox_max: (3,) float32 axis-aligned box corner (maximum).
        text: the query text.
    """

    instance: int
    similarity: float
    point_idx: Tensor
    centroid: Tensor
    bbox_min: Tensor
    bbox_max: Tensor
    text: str


def valid_feature_rows(features: Tensor) -> Tensor:
    """(K,) bool: rows that are finite and nonzero (a usable feature).

    Example:
        >>> valid_feature_rows(torch.tensor([[1.0, 0.0], [0.0, 0.0]])).tolist()
        [True, False]
    """
    return torch.isfinite(features).all(1) & (features.abs().sum(1) > 0)


def _checked_texts(texts: Sequence[str]) -> list[str]:
    texts = list(texts)
    if not texts:
        raise InputError("no query text given")
    if any(not isinstance(t, str) or not t.strip() for t in texts):
        raise InputError(f"query texts must be non-empty strings; got {texts!r}")
    return texts


def encode_texts(text_encoder: TextEncoder, texts: Sequence[str], channels: int) -> Tensor:
    """Encodes ``texts`` → (Q, channels) float32 L2-normalised features on the CPU.

    Raises:
        InputError: a text is empty, or the encoder's output is not (Q, channels) / not usable
            (e.g. a different CLIP model than the one that made the map's features).
    """
    texts = _checked_texts(texts)
    out = torch.as_tensor(text_encoder.encode_text(texts)).detach().to("cpu", torch.float32)
    if out.shape != (len(texts), channels):
        raise InputError(
            f"the text encoder gave features of shape {tuple(out.shape)} for {len(texts)} texts; "
            f"the map's features have {channels} channels (is it the CLIP model that made the map?)"
        )
    if not bool(valid_feature_rows(out).all()):
        raise InputError("the text encoder gave a zero or non-finite feature")
    return torch.nn.functional.normalize(out, dim=1)


def require_features(imap: FeatureMap, path: str | Path | None = None) -> Tensor:
    """The map's (K, C) features; an ``InputError`` (naming the map's file ``path`` when given)
    saying to run ``embed=clip`` when absent."""
    if imap.features is None:
        raise InputError(
            f"instance map {imap.scene_name} has no instance features; "
            "make it with embed=clip to query it by text",
            path=path,
        )
    return imap.features


def query_map(
    imap: FeatureMap, texts: Sequence[str], text_encoder: TextEncoder | None, top_k: int = 5
) -> list[list[QueryHit]]:
    """Ranks the map's instances for each text by cosine similarity, best first.

    Args:
        imap: the map; it needs features (a run with ``embed=clip``) unless it has no instances.
        texts: (Q,) query texts, e.g. ``["a water purifier", "shelf"]``.
        text_encoder: the CLIP model that made the map's features (unused, and may be None,
            for a map without instances).
        top_k: hits per text (fewer when fewer instances have features and points).

    Returns:
        Per text, up to ``top_k`` hits by decreasing similarity; ties keep the lower instance id
        first. Instances with a zero / non-finite feature or no points are left out; a map
        without instances (every one filtered out) gives an empty list per text.

    Raises:
        InputError: the map has no features, an instance has a non-finite point, ``top_k`` < 1,
            or the texts / encoder are unusable.
    """
    if int(top_k) < 1:
        raise InputError(f"top_k must be >= 1; got {top_k}")
    texts = _checked_texts(texts)
    sizes = imap.instance_sizes()  # (K,)
    if sizes.numel() == 0:
        return [[] for _ in texts]
    feats = require_features(imap).to("cpu", torch.float32)
    _check_instance_points(imap)
    if text_encoder is None:
        raise InputError("query_map needs a text encoder for a map with instances")
    text_feats = encode_texts(text_encoder, texts, feats.shape[1])  # (Q, C)
    usable = valid_feature_rows(feats) & (sizes > 0)  # (K,)
    candidates = torch.nonzero(usable).squeeze(1)  # (K',) ascending
    sims = text_feats @ torch.nn.functional.normalize(feats[candidates], dim=1).T  # (Q, K')
    results = []
    for q, text in enumerate(texts):
        order = torch.sort(sims[q], descending=True, stable=True).indices[: int(top_k)]
        results.append(
            [_hit(imap, int(candidates[j]), float(sims[q, j]), text) for j in order.tolist()]
        )
    return results


def _check_instance_points(imap: FeatureMap) -> None:
    """Refuses a map (built in memory; ``InstanceMap.load`` refuses such files) whose
    instances have a non-finite point: its centroid and box would be NaN."""
    bad = ~torch.isfinite(imap.points).all(1) & (imap.point_instance >= 0)  # (N,)
    if bool(bad.any()):
        first = int(torch.nonzero(bad)[0, 0])
        raise InputError(
            f"instance map {imap.scene_name}: {int(bad.sum())} points of its instances are not "
            f"finite (NaN or inf; the first is point {first}, of instance "
            f"{int(imap.point_instance[first])})"
        )


def _hit(imap: FeatureMap, instance: int, similarity: float, text: str) -> QueryHit:
    idx = torch.nonzero(imap.point_instance == instance).squeeze(1)  # (M,)
    pts = imap.points[idx].to(torch.float32)
    return QueryHit(
        instance=instance,
        similarity=similarity,
        point_idx=idx.to(torch.int64),
        centroid=pts.mean(0),
        bbox_min=pts.min(0).values,
        bbox_max=pts.max(0).values,
        text=text,
    )


def text_encoder_for(
    config: Mapping, overrides: Mapping | None = None, device: str | None = None
) -> TextEncoder:
    """Builds the CLIP text encoder a map was made with (``config["embed"]``), with overrides.

    The model keys are read from ``config["embed"]`` or, when it has no ``model``, from
    ``config["embed"]["encoder"]`` (the encoder's own config node).

    Args:
        config: the map's resolved run config.
        overrides: values for ``model`` / ``pretrained`` / ``checkpoint`` / ``cache_dir``
            that replace the map's (None values are ignored).
        device: torch device; None = CUDA when available, else CPU.

    A map's config is data (``ovmap.utils.readback``): only these four strings are read from it,
    and a checkpoint it names is loaded weights-only (open_clip's ``torch.load(...,
    weights_only=True)`` or safetensors), never unpickled as code.

    A map made with ``embed=simulated`` gets the simulated encoder it names (its plain settings
    only; ``SimulatedEncoder.from_config``) unless the overrides name a CLIP model.

    Raises:
        InputError: no model is named by the map or the overrides, or a value is not a string.
    """
    embed = dict(config.get("embed") or {}) if isinstance(config, Mapping) else {}
    nested = embed.get("encoder")  # e.g. {_target_: ovmap.embed.clip.load_open_clip, model: ...}
    from ovmap.embed.simulated import TARGET, SimulatedEncoder

    named = any(v is not None for k, v in (overrides or {}).items() if k in EMBED_KEYS)
    if isinstance(nested, Mapping) and nested.get("_target_") == TARGET and not named:
        return SimulatedEncoder.from_config(nested)  # embed=simulated: its text side, as data
    if isinstance(nested, Mapping) and "model" not in embed:
        embed = dict(nested)
    chosen = {k: embed.get(k) for k in EMBED_KEYS}
    chosen.update({k: v for k, v in (overrides or {}).items() if k in EMBED_KEYS and v is not None})
    wrong = {k: v for k, v in chosen.items() if v is not None and not isinstance(v, str)}
    if wrong:  # a map's config is data: names and paths only (the weights load weights-only)
        raise InputError(
            "the CLIP model must be named by strings (model, pretrained, checkpoint, cache_dir); "
            f"the map's config gives {', '.join(f'{k}={v!r}' for k, v in wrong.items())}"
        )
    if not chosen["model"]:
        raise InputError(
            "the map's config names no CLIP model (config['embed']['model']); "
            "make the map with embed=clip or name the model (--model/--pretrained)"
        )
    from ovmap.embed.clip import load_open_clip  # heavy (open_clip); only queries need it

    return load_open_clip(
        model=chosen["model"],
        pretrained=chosen["pretrained"],
        checkpoint=chosen["checkpoint"],
        cache_dir=chosen["cache_dir"],
        device="auto" if device is None else device,
    )
