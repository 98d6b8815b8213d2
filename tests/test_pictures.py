"""The run's pictures: prediction beside ground truth in error colours, AP in the title."""

import numpy as np
import torch
from PIL import Image

from ovmap.compare import FALSE_POSITIVE_COLOR, MISSED_COLOR, compare_instances, pair_palette
from ovmap.ops.geometry import vertex_normals
from ovmap.synthetic import make_synthetic_scene
from ovmap.viz import save_instance_picture, views_top


def _count(img, colour):
    return int((np.abs(img.astype(np.int64) - np.array(colour)).max(-1) == 0).sum())


def test_error_picture_pairs_colours_across_sides(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0)
    gt = scene.gt.instance_ids
    ids, inverse = torch.unique(gt, return_inverse=True)
    pred = torch.where(gt > 0, inverse, torch.full_like(gt, -1))
    big = torch.bincount(inverse).argsort(descending=True)
    counted = [int(i) for i in big if ids[i] // 1000 not in (0, 1, 3)][:3]
    pred[pred == counted[0]] = -1  # missed
    part = (pred == counted[1]).nonzero().squeeze(1)
    n = part.numel() // 3
    pred[part[:n]] = ids.numel()  # split in thirds: three false positives, one miss
    pred[part[n : 2 * n]] = ids.numel() + 1
    c = compare_instances(pred, gt)
    assert c.missed.sum() >= 2 and c.false_positive.sum() >= 2
    size = (240, 320)
    path = save_instance_picture(
        tmp_path / "p.png", scene.points, pred, gt, scene.name, size=size,
        normals=vertex_normals(scene.points, scene.faces),
    )  # fmt: skip
    img = np.asarray(Image.open(path).convert("RGB"))
    h, w = size
    top = views_top(2)  # the scene's name and its AP
    left, right = img[top : top + 2 * h, :w], img[top : top + 2 * h, w:]
    assert _count(left, FALSE_POSITIVE_COLOR) > 30
    assert _count(right, FALSE_POSITIVE_COLOR) == 0
    assert _count(right, MISSED_COLOR) > 30 and _count(left, MISSED_COLOR) == 0
    palette = pair_palette(c.gt_ids.numel())
    both = [j for j in range(c.gt_ids.numel()) if c.gt_match[j] >= 0]
    shared = [j for j in both if _count(left, palette[j]) > 10 and _count(right, palette[j]) > 10]
    assert len(shared) >= 5  # matched pairs: one colour on both sides
    assert (img[:top, :300] < 100).any() and (img[top + 2 * h :] < 100).any()  # title, legend


def test_picture_without_ground_truth(tmp_path):
    scene = make_synthetic_scene("tiny", seed=0)
    pred = torch.zeros(scene.points.shape[0], dtype=torch.int64)
    path = save_instance_picture(tmp_path / "q.png", scene.points, pred, None, "s", size=(60, 80))
    with Image.open(path) as img:
        assert img.size[0] == 80  # one column: the prediction
