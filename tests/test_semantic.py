"""Zero-shot semantic labels: the right class, benchmark ids, template, featureless instances, cache."""

import pytest
import torch

from eval.benchmarks import get_benchmark
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.semantic import classify_instances, clear_text_cache, prompts, semantic_labels


class PromptEncoder:
    """Prompt i of ``known`` → one-hot e_i (times 2, unnormalised); records the texts it saw."""

    def __init__(self, known, channels=None):
        self.index = {t: i for i, t in enumerate(known)}
        self.channels = channels or len(known)
        self.calls = []

    def encode_text(self, texts):
        self.calls.append(list(texts))
        out = torch.zeros(len(texts), self.channels)
        for row, t in enumerate(texts):
            out[row, self.index[t]] = 2.0
        return out


@pytest.fixture(autouse=True)
def _fresh_cache():
    clear_text_cache()
    yield
    clear_text_cache()


NAMES = ["chair", "table", "lamp"]


def test_classify_picks_best_class_and_marks_featureless():
    enc = PromptEncoder(prompts(NAMES), channels=4)
    feats = torch.tensor(
        [
            [0.1, 0.9, 0.0, 0.0],  # table
            [0.0, 0.0, 0.0, 0.0],  # no feature
            [0.0, 0.0, -1.0, 0.0],  # anti-lamp: best is a 0 (chair, lowest index)
            [0.6, 0.0, 0.8, 0.0],  # lamp
            [0.5, 0.5, 0.0, 0.0],  # tie chair/table → chair
            [float("nan"), 0.0, 0.0, 0.0],  # not finite → no feature
        ]
    )
    out = classify_instances(feats, NAMES, enc)
    assert out.label_index.dtype == torch.int64
    assert out.label_index.tolist() == [1, -1, 0, 2, 0, -1]
    unit = torch.nn.functional.normalize(feats[[0, 2, 3, 4]], dim=1)
    assert torch.allclose(out.similarities[[0, 2, 3, 4]], unit[:, :3], atol=1e-6)
    assert out.similarities[[1, 5]].tolist() == [[0.0] * 3] * 2
    expected = [0.9 / (0.82**0.5), 0.0, 0.0, 0.8, 0.5**0.5, 0.0]
    assert out.score.tolist() == pytest.approx(expected, abs=1e-6)
    assert enc.calls == [["a chair in a scene", "a table in a scene", "a lamp in a scene"]]


def test_template_applied_and_cached():
    enc = PromptEncoder(prompts(NAMES) + prompts(NAMES, "a photo of a {}."), channels=6)
    feats = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    out = classify_instances(feats, NAMES, enc, template="a photo of a {}.")
    assert out.label_index.tolist() == [1] and out.score.tolist() == [1.0]
    classify_instances(feats, NAMES, enc, template="a photo of a {}.")  # cached
    classify_instances(feats, NAMES, enc)  # another template: encoded once more
    classify_instances(feats, NAMES[:2], enc)  # other classes: once more
    assert enc.calls == [
        ["a photo of a chair.", "a photo of a table.", "a photo of a lamp."],
        ["a chair in a scene", "a table in a scene", "a lamp in a scene"],
        ["a chair in a scene", "a table in a scene"],
    ]
    other = PromptEncoder(prompts(NAMES), channels=6)  # another encoder: its own features
    classify_instances(feats, NAMES, other)
    assert len(other.calls) == 1
    with pytest.raises(InputError, match="must contain"):
        classify_instances(feats, NAMES, enc, template="a photo")
    with pytest.raises(InputError, match="no class names"):
        classify_instances(feats, [], enc)


def _map(feats):
    k = feats.shape[0]
    return InstanceMap(
        scene_name="s",
        points=torch.rand(k, 3),
        colors=torch.zeros(k, 3, dtype=torch.uint8),
        point_instance=torch.arange(k),
        scores=torch.ones(k),
        features=feats,
    )


@pytest.mark.parametrize(
    ("name", "picks", "ids"),
    [
        # ScanNet200 (198 classes, wall/floor out): chair 2, table 4, office chair 10.
        ("scannet200", ["table", "chair", "office chair"], [4, 2, 10]),
        # Replica (48 classes): bed 7, basket 3, bin 10.
        ("replica", ["bed", "basket", "bin"], [7, 3, 10]),
    ],
)
def test_semantic_labels_benchmark_ids(name, picks, ids):
    bench = get_benchmark(name)
    assert len(bench.class_names) == {"scannet200": 198, "replica": 48}[name]
    enc = PromptEncoder(prompts(bench.class_names))
    feats = torch.zeros(len(picks) + 1, len(bench.class_names))  # last instance: no feature
    for row, cls in enumerate(picks):
        feats[row, bench.class_names.index(cls)] = 1.0
        feats[row, (bench.class_names.index(cls) + 1) % len(bench.class_names)] = 0.3
    for benchmark in (name, bench):
        label_ids, scores = semantic_labels(_map(feats), benchmark, enc)
        assert label_ids.dtype == torch.int64 and label_ids.tolist() == [*ids, -1]
        assert scores.tolist() == pytest.approx([1 / 1.09**0.5] * 3 + [0.0], abs=1e-6)
    assert len(enc.calls) == 1  # the class prompts were encoded once


def test_semantic_labels_errors():
    enc = PromptEncoder(["x"])
    m = _map(torch.ones(2, 1))
    with pytest.raises(InputError, match="class-agnostic"):
        semantic_labels(m, "class_agnostic", enc)
    m.features = None
    with pytest.raises(InputError, match="embed=clip"):
        semantic_labels(m, "replica", enc)


def test_semantic_scores_combine_the_instance_score_and_the_similarity():
    from ovmap.semantic import semantic_scores

    inst, sim = torch.tensor([2.0, 1.0, 0.5]), torch.tensor([0.3, -0.1, 0.8])
    assert semantic_scores(inst, sim, "instance").tolist() == inst.tolist()
    assert semantic_scores(inst, sim, "similarity").tolist() == pytest.approx(sim.tolist())
    assert semantic_scores(inst, sim, "product").tolist() == pytest.approx([0.6, 0.0, 0.4])
    with pytest.raises(InputError, match="semantic_score must be one of"):
        semantic_scores(inst, sim, "max")
    with pytest.raises(InputError, match=r"\(3,\) instance scores"):
        semantic_scores(inst, sim[:2], "product")
