"""The ScanNet instance protocol (BenchmarkScripts ``evaluate_semantic_instance.py``), vectorised."""

# Shape letters: N mesh vertices, P predictions of a scene, G GT instances of a scene, E
# (prediction, GT) pairs sharing a label and at least one vertex, C classes, T IoU thresholds.
# GT ids are label_id * 1000 + instance per vertex, 0 = unannotated. The numbers are those of the
# reference script, quirks included: greedy matching in GT order (predictions in file order) with
# strict IoU > t; a second prediction on an already matched GT is a false positive carrying the
# lower score and stays free to match another GT; an unmatched prediction mostly on void or
# too-small GT is ignored; the precision-recall curve is integrated without a monotone envelope.

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import NamedTuple

import numpy as np

from eval.errors import EvalInputError

OVERLAPS = np.append(np.arange(0.5, 0.95, 0.05), 0.25)
"""(T,) = (10,) IoU thresholds 0.50, 0.55, ..., 0.90 and 0.25, in the reference's order."""
OVERLAPS.flags.writeable = False

MIN_REGION_SIZE = 100
"""GT instances and predictions with fewer vertices than this are left out."""

INSTANCE_ID_BASE = 1000
"""GT id = label_id * 1000 + instance; ids below 1000 are not instances."""

_CHUNK_ENTRIES = 1 << 24  # mask entries per bincount block: bounds the memory of np.nonzero


class SceneMatches(NamedTuple):
    """Everything the protocol needs from one scene, without its masks.

    Only predictions of an evaluated class with at least ``min_region_size`` vertices are kept,
    in their input (file) order. Pairs are sorted by GT, then by prediction.

    Attributes:
        name: the scene's name.
        gt_instance_ids: (G,) int64 GT ids (``label_id * 1000 + instance``), ascending.
        gt_labels: (G,) int64 class id each GT instance is evaluated under.
        gt_vert_counts: (G,) int64 vertices of each GT instance.
        pred_index: (P,) int64 position of each kept prediction in the scene's input.
        pred_labels: (P,) int64 class id of each kept prediction.
        pred_vert_counts: (P,) int64 vertices of each kept prediction.
        pred_scores: (P,) float64 confidences.
        pred_void_intersections: (P,) int64 vertices of the prediction on void (unannotated or
            not an evaluated class).
        pair_gt: (E,) int64 GT index of each same-label pair with a nonzero intersection.
        pair_pred: (E,) int64 prediction index of each pair.
        pair_intersections: (E,) int64 shared vertices of each pair.
    """

    name: str
    gt_instance_ids: np.ndarray
    gt_labels: np.ndarray
    gt_vert_counts: np.ndarray
    pred_index: np.ndarray
    pred_labels: np.ndarray
    pred_vert_counts: np.ndarray
    pred_scores: np.ndarray
    pred_void_intersections: np.ndarray
    pair_gt: np.ndarray
    pair_pred: np.ndarray
    pair_intersections: np.ndarray


class Averages(NamedTuple):
    """Protocol means of a (C, T) AP array.

    Attributes:
        ap: nanmean over classes × the nine thresholds 0.50..0.90.
        ap50: nanmean over classes at IoU 0.5.
        ap25: nanmean over classes at IoU 0.25.
        class_ap: (C,) mean over the nine thresholds per class (NaN without GT).
        class_ap50: (C,) AP at 0.5 per class.
        class_ap25: (C,) AP at 0.25 per class.
    """

    ap: float
    ap50: float
    ap25: float
    class_ap: np.ndarray
    class_ap50: np.ndarray
    class_ap25: np.ndarray


def _vertex_codes(
    gt_ids: np.ndarray, class_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numbers the GT instances and codes every vertex by the instance it belongs to.

    Returns:
        gt_instance_ids: (G,) ascending ids of instances of an evaluated class.
        gt_vert_counts: (G,) their vertex counts.
        vertex_code: (N,) int64 instance index 0..G-1, G = void, G + 1 = neither (an id 0 vertex
            when class 0 is evaluated, as the reference does).
    """
    valid = np.isin(gt_ids // INSTANCE_ID_BASE, class_ids)  # (N,)
    annotated = valid & (gt_ids != 0)
    gt_instance_ids, inverse, gt_vert_counts = np.unique(
        gt_ids[annotated], return_inverse=True, return_counts=True
    )
    g = gt_instance_ids.shape[0]
    vertex_code = np.where(valid, g + 1, g).astype(np.int64)
    vertex_code[annotated] = inverse.reshape(-1)
    return gt_instance_ids.astype(np.int64), gt_vert_counts.astype(np.int64), vertex_code


def count_intersections(
    pred_masks: np.ndarray, vertex_code: np.ndarray, num_codes: int
) -> np.ndarray:
    """Counts the vertices each prediction shares with each vertex code.

    One ``np.bincount`` over the flat ``np.flatnonzero`` entries of the masks, in blocks of
    rows so the index arrays stay bounded whatever the masks' density.

    Args:
        pred_masks: (P, N) bool masks.
        vertex_code: (N,) int64 code of each vertex in 0..num_codes-1.
        num_codes: number of codes.

    Returns:
        (P, num_codes) int64 counts; row sums are the masks' vertex counts.

    Example:
        >>> masks = np.array([[True, True, False], [False, True, True]])
        >>> count_intersections(masks, np.array([0, 1, 1]), 2).tolist()
        [[1, 1], [0, 2]]
    """
    p, n = pred_masks.shape
    counts = np.zeros((p, num_codes), dtype=np.int64)
    block = max(1, _CHUNK_ENTRIES // max(n, 1))
    for start in range(0, p, block):
        sub = pred_masks[start : start + block]  # (b, N) view
        flat = np.flatnonzero(sub)  # 1-D is several times faster than 2-D np.nonzero
        rows = flat // n
        codes = rows * num_codes + vertex_code[flat - rows * n]
        counts[start : start + sub.shape[0]] = np.bincount(
            codes, minlength=sub.shape[0] * num_codes
        ).reshape(sub.shape[0], num_codes)
    return counts


def match_scene(
    gt_ids: np.ndarray,
    pred_masks: np.ndarray,
    pred_labels: np.ndarray,
    pred_scores: np.ndarray,
    class_ids: Sequence[int] | np.ndarray,
    *,
    agnostic_label: int | None = None,
    min_region_size: int = MIN_REGION_SIZE,
    name: str = "",
) -> SceneMatches:
    """Assigns one scene's predictions to its GT instances (``assign_instances_for_scan``).

    Args:
        gt_ids: (N,) int64 ``label_id * 1000 + instance`` per vertex, 0 = unannotated.
        pred_masks: (P, N) bool predicted masks, in file order.
        pred_labels: (P,) int class id of each prediction.
        pred_scores: (P,) float confidence of each prediction.
        class_ids: class ids whose GT is evaluated; vertices of other classes are void.
        agnostic_label: when given, every GT instance of ``class_ids`` and every prediction
            (whatever its label) is relabelled to this one class.
        min_region_size: predictions with fewer vertices are dropped.
        name: the scene's name, kept in the result.

    Returns:
        The scene's compact matches; the masks are not referenced by it.

    Example:
        >>> gt = np.repeat([0, 2001, 2002], 100)
        >>> masks = np.zeros((1, 300), bool); masks[0, 100:250] = True
        >>> m = match_scene(gt, masks, np.array([2]), np.array([0.9]), [2])
        >>> m.gt_vert_counts.tolist(), m.pair_intersections.tolist()
        ([100, 100], [100, 50])
    """
    gt_ids = np.asarray(gt_ids, dtype=np.int64)
    pred_masks = np.asarray(pred_masks, dtype=bool)
    if pred_masks.ndim != 2 or pred_masks.shape[1] != gt_ids.shape[0]:
        raise EvalInputError(
            f"scene {name!r}: pred_masks must be (P, N) with N = {gt_ids.shape[0]}; "
            f"got {pred_masks.shape}"
        )
    class_ids = np.asarray(class_ids, dtype=np.int64)
    gt_instance_ids, gt_vert_counts, vertex_code = _vertex_codes(gt_ids, class_ids)
    g = gt_instance_ids.shape[0]
    if agnostic_label is None:
        gt_labels = gt_instance_ids // INSTANCE_ID_BASE
        labels = np.asarray(pred_labels, dtype=np.int64)
        evaluated = np.isin(labels, class_ids)
    else:
        gt_labels = np.full(g, agnostic_label, dtype=np.int64)
        labels = np.full(pred_masks.shape[0], agnostic_label, dtype=np.int64)
        evaluated = np.ones(pred_masks.shape[0], dtype=bool)
    counts = count_intersections(pred_masks, vertex_code, g + 2)  # (P_all, G + 2)
    vert_counts = counts.sum(axis=1)  # every vertex has exactly one code
    rows = np.flatnonzero(evaluated & (vert_counts >= min_region_size))  # (P,)
    counts = counts[rows]  # (P, G + 2)
    pred_labels_kept = labels[rows]
    same_label = pred_labels_kept[:, None] == gt_labels[None, :]  # (P, G)
    pair_gt, pair_pred = np.nonzero(((counts[:, :g] > 0) & same_label).T)  # sorted by GT, pred
    return SceneMatches(
        name=name,
        gt_instance_ids=gt_instance_ids,
        gt_labels=gt_labels,
        gt_vert_counts=gt_vert_counts,
        pred_index=rows.astype(np.int64),
        pred_labels=pred_labels_kept,
        pred_vert_counts=vert_counts[rows].astype(np.int64),
        pred_scores=np.asarray(pred_scores, dtype=np.float64)[rows],
        pred_void_intersections=counts[:, g],
        pair_gt=pair_gt.astype(np.int64),
        pair_pred=pair_pred.astype(np.int64),
        pair_intersections=counts[pair_pred, pair_gt],
    )


class _ClassInScene(NamedTuple):
    """One class of one scene, with local GT / prediction indices (see SceneMatches)."""

    gt_instance_ids: np.ndarray
    gt_vert_counts: np.ndarray
    pred_vert_counts: np.ndarray
    pred_scores: np.ndarray
    pred_void_intersections: np.ndarray
    pair_gt: np.ndarray
    pair_pred: np.ndarray
    pair_intersections: np.ndarray


def _select_class(scene: SceneMatches, label: int) -> _ClassInScene:
    gt_sel = np.flatnonzero(scene.gt_labels == label)
    pred_sel = np.flatnonzero(scene.pred_labels == label)
    gt_local = np.full(scene.gt_labels.shape[0], -1, dtype=np.int64)
    gt_local[gt_sel] = np.arange(gt_sel.shape[0])
    pred_local = np.full(scene.pred_labels.shape[0], -1, dtype=np.int64)
    pred_local[pred_sel] = np.arange(pred_sel.shape[0])
    pair_sel = scene.gt_labels[scene.pair_gt] == label  # pairs share their label
    return _ClassInScene(
        gt_instance_ids=scene.gt_instance_ids[gt_sel],
        gt_vert_counts=scene.gt_vert_counts[gt_sel],
        pred_vert_counts=scene.pred_vert_counts[pred_sel],
        pred_scores=scene.pred_scores[pred_sel],
        pred_void_intersections=scene.pred_void_intersections[pred_sel],
        pair_gt=gt_local[scene.pair_gt[pair_sel]],
        pair_pred=pred_local[scene.pair_pred[pair_sel]],
        pair_intersections=scene.pair_intersections[pair_sel],
    )


class ScoredExamples(NamedTuple):
    """The detections one class of one scene contributes at one IoU threshold.

    Attributes:
        y_true: (D,) float64 1 = true positive, 0 = false positive.
        y_score: (D,) float64 their confidences.
        hard_false_negatives: GT instances no prediction matched.
    """

    y_true: np.ndarray
    y_score: np.ndarray
    hard_false_negatives: int


def _greedy_match(
    cand_gt: list[int], cand_pred: list[int], scores: list[float], num_pred: int
) -> tuple[list[float], list[float]]:
    """The reference's greedy loop over candidate pairs (IoU > t), sorted by GT then prediction.

    Returns:
        The score of each matched GT, and the lower score of each duplicate match.
    """
    visited = [False] * num_pred
    matched: list[float] = []
    duplicates: list[float] = []
    current_gt = -1
    for g, p in zip(cand_gt, cand_pred):
        if visited[p]:
            continue
        if g != current_gt:  # first free prediction over the threshold: the GT's match
            current_gt = g
            matched.append(scores[p])
            visited[p] = True
        else:  # already matched: the lower score is a false positive, p stays free
            duplicates.append(min(matched[-1], scores[p]))
            matched[-1] = max(matched[-1], scores[p])
    return matched, duplicates


def _class_examples(
    cls: _ClassInScene, overlaps: np.ndarray, min_region_size: int
) -> list[ScoredExamples]:
    """Scores one class of one scene at every threshold (the body of ``evaluate_matches``)."""
    gt_vc = cls.gt_vert_counts
    inter = cls.pair_intersections
    iou = inter / (gt_vc[cls.pair_gt] + cls.pred_vert_counts[cls.pair_pred] - inter)  # (E,)
    eligible = (cls.gt_instance_ids >= INSTANCE_ID_BASE) & (gt_vc >= min_region_size)
    ignored_pair = (cls.gt_instance_ids[cls.pair_gt] < INSTANCE_ID_BASE).astype(np.int64) + (
        gt_vc[cls.pair_gt] < min_region_size
    )
    num_pred = cls.pred_scores.shape[0]
    ignored = cls.pred_void_intersections + np.bincount(
        cls.pair_pred, weights=inter * ignored_pair, minlength=num_pred
    )
    ignore_ratio = ignored / np.maximum(cls.pred_vert_counts, 1)  # (P,)
    num_t = overlaps.shape[0]
    over = iou[None, :] > overlaps[:, None]  # (T, E)
    t_idx, e_idx = np.nonzero(over)
    found_gt = np.bincount(t_idx * num_pred + cls.pair_pred[e_idx], minlength=num_t * num_pred)
    false_pos = (found_gt.reshape(num_t, num_pred) == 0) & (
        ignore_ratio[None, :] <= overlaps[:, None]
    )  # (T, P)
    candidates = over & eligible[cls.pair_gt][None, :]  # (T, E)
    pair_gt, pair_pred, scores = (
        cls.pair_gt.tolist(),
        cls.pair_pred.tolist(),
        cls.pred_scores.tolist(),
    )
    num_eligible = int(eligible.sum())
    out = []
    for t in range(num_t):
        cand = np.flatnonzero(candidates[t]).tolist()
        matched, duplicates = _greedy_match(
            [pair_gt[e] for e in cand], [pair_pred[e] for e in cand], scores, num_pred
        )
        fp_scores = cls.pred_scores[false_pos[t]]
        num_examples = len(matched) + len(duplicates) + fp_scores.shape[0]
        y_true = np.zeros(num_examples)
        y_true[: len(matched)] = 1.0
        out.append(
            ScoredExamples(
                y_true=y_true,
                y_score=np.concatenate(
                    [np.asarray(matched + duplicates, dtype=np.float64), fp_scores]
                ),
                hard_false_negatives=num_eligible - len(matched),
            )
        )
    return out


def average_precision(y_true: np.ndarray, y_score: np.ndarray, hard_false_negatives: int) -> float:
    """Area under the reference's precision-recall curve (no monotone envelope).

    The curve gets an artificial (R = 0, P = 1) point and AP = Σ P_i (R_{i-1} − R_{i+1}) / 2.
    Empty inputs (every unmatched prediction ignored) give 0. Without any positive (no true
    example and no hard false negative) recall is undefined and the result is NaN, the value the
    protocol gives a class without GT.

    Args:
        y_true: (D,) 1 = true positive, 0 = false positive.
        y_score: (D,) finite confidences.
        hard_false_negatives: GT instances no prediction matched.

    Returns:
        The average precision in [0, 1].

    Example:
        >>> average_precision(np.array([1.0, 1.0, 0.0]), np.ones(3), 1)  # R = 2/3, P = 2/3
        0.5555555555555556
    """
    y_true = np.asarray(y_true, dtype=np.float64)
    y_score = np.asarray(y_score, dtype=np.float64)
    order = np.argsort(y_score, kind="stable")
    y_true_sorted_cumsum = np.cumsum(y_true[order])
    _, unique_indices = np.unique(y_score[order], return_index=True)
    num_examples = y_score.shape[0]
    num_true = y_true_sorted_cumsum[-1] if num_examples > 0 else 0.0
    if num_true + hard_false_negatives == 0:
        return float("nan")
    cumsum = np.append(y_true_sorted_cumsum, 0.0)[unique_indices - 1]  # index -1 reads the 0
    tp = num_true - cumsum
    fp = num_examples - unique_indices - tp  # tp + fp = num_examples - index >= 1
    fn = cumsum + hard_false_negatives
    precision = np.append(tp / (tp + fp), 1.0)
    recall = np.append(tp / (tp + fn), 0.0)
    recall_for_conv = np.concatenate([recall[:1], recall, [0.0]])
    step_widths = np.convolve(recall_for_conv, [-0.5, 0, 0.5], "valid")
    return float(np.dot(precision, step_widths))


def evaluate_matches(
    scenes: Iterable[SceneMatches],
    class_ids: Sequence[int] | np.ndarray,
    *,
    overlaps: np.ndarray = OVERLAPS,
    min_region_size: int = MIN_REGION_SIZE,
) -> np.ndarray:
    """AP per class and IoU threshold over all scenes (``evaluate_matches``).

    Args:
        scenes: the scenes' matches, from :func:`match_scene`.
        class_ids: (C,) evaluated class ids, in output order.
        overlaps: (T,) IoU thresholds.
        min_region_size: GT instances with fewer vertices are ignored.

    Returns:
        (C, T) float64 AP; NaN for a class without GT, 0 for a class with GT and no prediction.

    Example:
        >>> gt = np.repeat([0, 2001], 100)
        >>> masks = (gt == 2001)[None]
        >>> m = match_scene(gt, masks, np.array([2]), np.array([1.0]), [2, 5])
        >>> evaluate_matches([m], [2, 5])[:, 0].tolist()
        [1.0, nan]
    """
    class_ids = [int(c) for c in class_ids]
    column = {c: i for i, c in enumerate(class_ids)}
    num_t = len(overlaps)
    y_true: list[list[list[np.ndarray]]] = [[[] for _ in range(num_t)] for _ in class_ids]
    y_score: list[list[list[np.ndarray]]] = [[[] for _ in range(num_t)] for _ in class_ids]
    hard_fn = np.zeros((len(class_ids), num_t), dtype=np.int64)
    has_gt = np.zeros(len(class_ids), dtype=bool)
    has_pred = np.zeros(len(class_ids), dtype=bool)
    for scene in scenes:
        for label in np.union1d(scene.gt_labels, scene.pred_labels).tolist():
            c = column.get(label)
            if c is None:
                continue
            cls = _select_class(scene, label)
            eligible = (cls.gt_instance_ids >= INSTANCE_ID_BASE) & (
                cls.gt_vert_counts >= min_region_size
            )
            has_gt[c] |= bool(eligible.any())
            has_pred[c] |= cls.pred_scores.shape[0] > 0
            for t, examples in enumerate(_class_examples(cls, overlaps, min_region_size)):
                y_true[c][t].append(examples.y_true)
                y_score[c][t].append(examples.y_score)
                hard_fn[c, t] += examples.hard_false_negatives
    ap = np.full((len(class_ids), num_t), np.nan)
    for c in range(len(class_ids)):
        if not has_gt[c]:
            continue
        for t in range(num_t):
            if has_pred[c]:
                ap[c, t] = average_precision(
                    np.concatenate(y_true[c][t]), np.concatenate(y_score[c][t]), int(hard_fn[c, t])
                )
            else:
                ap[c, t] = 0.0
    return ap


def nanmean(values: np.ndarray) -> float:
    """Mean of the non-NaN values; NaN (and no warning) when there are none.

    Example:
        >>> nanmean(np.array([0.5, np.nan, 1.0])), nanmean(np.array([np.nan]))
        (0.75, nan)
    """
    values = np.asarray(values, dtype=np.float64)
    finite = values[~np.isnan(values)]
    return float(finite.mean()) if finite.size else float("nan")


def compute_averages(ap: np.ndarray, overlaps: np.ndarray = OVERLAPS) -> Averages:
    """The protocol's means of a (C, T) AP array (``compute_averages``).

    Args:
        ap: (C, T) AP per class and threshold, NaN for classes without GT.
        overlaps: (T,) the thresholds of ``ap``'s columns; must hold 0.5 and 0.25.

    Returns:
        Overall and per-class AP (mean over 0.50..0.90), AP50 and AP25.

    Example:
        >>> compute_averages(np.array([[1.0] * 9 + [1.0], [np.nan] * 10])).ap
        1.0
    """
    ap = np.asarray(ap, dtype=np.float64)
    at_25 = np.isclose(overlaps, 0.25)
    at_50 = np.isclose(overlaps, 0.5)
    if ap.ndim != 2 or ap.shape[1] != len(overlaps) or not at_25.any() or not at_50.any():
        raise EvalInputError(
            f"ap must be (C, {len(overlaps)}) with IoU 0.5 and 0.25; got {ap.shape}"
        )
    main = ~at_25
    return Averages(
        ap=nanmean(ap[:, main]),
        ap50=nanmean(ap[:, at_50]),
        ap25=nanmean(ap[:, at_25]),
        class_ap=ap[:, main].mean(axis=1),
        class_ap50=ap[:, at_50].mean(axis=1),
        class_ap25=ap[:, at_25].mean(axis=1),
    )
