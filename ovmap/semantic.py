"""Zero-shot semantic labels of instances: the benchmark class whose prompt best matches each one.

Each class name is put in a prompt template (``"a {} in a scene"``), encoded by the CLIP text
encoder, L2-normalised, and compared by cosine similarity with the (K, C) instance features; an
instance takes the class of highest similarity (no softmax). Instances whose feature is zero or
not finite get label -1 and score 0: the evaluator ignores labels outside the benchmark's classes,
so they are simply not scored. Text features are cached in memory per (encoder, template, classes).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor

from ovmap.errors import InputError
from ovmap.query import TextEncoder, encode_texts, require_features, valid_feature_rows

if TYPE_CHECKING:
    from eval.benchmarks import Benchmark
    from ovmap.map import InstanceMap

DEFAULT_TEMPLATE = "a {} in a scene"

SEMANTIC_SCORES = ("instance", "similarity", "product")
"""What a semantic prediction is ranked by (``eval.semantic_score``; see ``semantic_scores``)."""

_TEXT_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
"""encoder → {(template, classes): (L, C) text features}; dropped with the encoder."""


class SemanticLabels(NamedTuple):
    """Classes of K instances among L class names.

    Attributes:
        label_index: (K,) int64 index into the class names of each instance's best class, -1 for
            an instance without a feature.
        score: (K,) float32 cosine similarity of that class (0 without a feature).
        similarities: (K, L) float32 cosine similarity of every instance with every class.
    """

    label_index: Tensor
    score: Tensor
    similarities: Tensor


def prompts(class_names: Sequence[str], template: str = DEFAULT_TEMPLATE) -> list[str]:
    """The class names put in ``template`` (its ``{}``).

    Example:
        >>> prompts(["chair", "trash can"], "a photo of a {}.")
        ['a photo of a chair.', 'a photo of a trash can.']
    """
    if "{}" not in template:
        raise InputError(f"the prompt template must contain '{{}}' for the class; got {template!r}")
    return [template.replace("{}", name) for name in class_names]


def class_text_features(
    class_names: Sequence[str], text_encoder: TextEncoder, template: str, channels: int
) -> Tensor:
    """(L, channels) L2-normalised text features of the prompts, cached per encoder."""
    key = (template, tuple(class_names))
    try:
        per_encoder = _TEXT_CACHE.setdefault(text_encoder, {})
    except TypeError:  # an encoder that can't be weakly referenced: no cache
        per_encoder = {}
    feats = per_encoder.get(key)
    if feats is None or feats.shape[1] != channels:
        feats = encode_texts(text_encoder, prompts(class_names, template), channels)
        per_encoder[key] = feats
    return feats


def clear_text_cache() -> None:
    """Forgets every cached class text feature."""
    _TEXT_CACHE.clear()


def classify_instances(
    features: Tensor,
    class_names: Sequence[str],
    text_encoder: TextEncoder,
    template: str = DEFAULT_TEMPLATE,
) -> SemanticLabels:
    """The best-matching class of each instance feature.

    Args:
        features: (K, C) instance features (normalised here; zero / non-finite rows = none).
        class_names: (L,) class names.
        text_encoder: the CLIP model that made the features.
        template: prompt with ``{}`` where the class name goes.

    Returns:
        Labels, scores and the full (K, L) similarities; ties go to the lower class index.
    """
    class_names = list(class_names)
    if not class_names:
        raise InputError("no class names to label instances with")
    if features.ndim != 2:
        raise InputError(f"features must be (K, C); got {tuple(features.shape)}")
    feats = features.detach().to("cpu", torch.float32)
    text = class_text_features(class_names, text_encoder, template, feats.shape[1])  # (L, C)
    valid = valid_feature_rows(feats)  # (K,)
    unit = torch.nn.functional.normalize(torch.where(valid[:, None], feats, 0.0), dim=1)
    sims = unit @ text.T  # (K, L); rows of invalid instances are 0
    score, index = sims.max(1)
    index = torch.where(valid, index, -1).to(torch.int64)
    score = torch.where(valid, score, 0.0).to(torch.float32)
    return SemanticLabels(index, score, sims)


def semantic_scores(instance: Tensor, similarity: Tensor, how: str = "instance") -> Tensor:
    """(K,) float32 the score each instance's semantic prediction is ranked by.

    - ``instance``: the map's own score (``score.method``), whatever the class: the ranking of the
      class-agnostic table, reused.
    - ``similarity``: the cosine similarity of its class's prompt (OpenMask3D's released
      ``compute_classes_per_mask``; its evaluation script itself scores every mask 1.0).
    - ``product``: instance score × similarity (negative similarities count as 0): how sure the
      map is of the instance times how well its class fits (ovmap's; peers that rank semantic
      predictions combine a mask confidence with a class confidence in this way).

    Args:
        instance: (K,) the map's scores (``InstanceMap.scores``).
        similarity: (K,) each instance's best-class cosine similarity (``semantic_labels``).
        how: one of ``SEMANTIC_SCORES``.

    Example:
        >>> t = torch.tensor
        >>> semantic_scores(t([2.0, 1.0]), t([0.25, -0.5]), "product").tolist()
        [0.5, 0.0]
    """
    if how not in SEMANTIC_SCORES:
        raise InputError(
            f"eval.semantic_score must be one of {', '.join(SEMANTIC_SCORES)}; got {how!r}"
        )
    if instance.shape != similarity.shape:
        raise InputError(
            f"semantic_scores: {tuple(instance.shape)} instance scores but "
            f"{tuple(similarity.shape)} similarities"
        )
    instance = instance.detach().cpu().to(torch.float32)
    similarity = similarity.detach().cpu().to(torch.float32)
    if how == "instance":
        return instance
    if how == "similarity":
        return similarity
    return instance * similarity.clamp_min(0.0)


def semantic_labels(
    imap: InstanceMap,
    benchmark: str | Benchmark,
    text_encoder: TextEncoder,
    template: str = DEFAULT_TEMPLATE,
) -> tuple[Tensor, Tensor]:
    """Benchmark class ids of the map's instances, for semantic evaluation.

    Args:
        imap: a map with features (made with ``embed=clip``).
        benchmark: ``"scannet200"`` (198 classes), ``"replica"`` (48) or a ``Benchmark``.
        text_encoder: the CLIP model that made the map's features.
        template: prompt with ``{}`` where the class name goes.

    Returns:
        ``(label_ids (K,) int64, scores (K,) float32)``: the benchmark class id of each instance
        and its cosine similarity; -1 / 0 for an instance without a feature.

    Raises:
        InputError: no features, or a class-agnostic benchmark (nothing to label).
    """
    from eval.benchmarks import get_benchmark  # eval is a sibling package; import on use

    feats = require_features(imap)
    bench = get_benchmark(benchmark) if isinstance(benchmark, str) else benchmark
    if bench.agnostic:
        raise InputError(f"benchmark {bench.name!r} is class-agnostic: no classes to label with")
    labels = classify_instances(feats, bench.class_names, text_encoder, template)
    ids = torch.tensor(bench.class_ids, dtype=torch.int64)
    label_ids = torch.where(labels.label_index >= 0, ids[labels.label_index.clamp(min=0)], -1)
    return label_ids, labels.score
