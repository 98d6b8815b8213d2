"""Open vocabulary end to end: CLIP features (random-weight ViT-B-32), ScanNet200 semantic AP
with head/common/tail, and `ovmap-query` on the saved map."""

import json

import pytest
import torch

from ovmap.map import InstanceMap


@pytest.mark.slow
def test_embed_semantic_eval_and_query_cli(tmp_path, scripts):
    out = tmp_path / "run"
    scripts.run(
        "ovmap",
        "dataset.preset=tiny",
        "embed=clip",
        "embed.encoder.model=ViT-B-32",
        "embed.encoder.pretrained=null",
        "eval=scannet200",
        "pictures=false",
        "export_benchmark=true",
        f"hydra.run.dir={out}",
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["benchmark"] == "scannet200"
    assert {"ap", "ap50", "ap25", "head", "common", "tail"} <= metrics.keys()
    imap = InstanceMap.load(out / "maps" / "synthetic_tiny_s0.npz")
    assert imap.features is not None and imap.features.shape[0] == imap.num_instances
    norms = imap.features.norm(dim=1)
    assert torch.allclose(norms[norms > 0], torch.ones_like(norms[norms > 0]), atol=1e-4)
    labels = [
        line.split()[1]
        for line in (out / "benchmark" / "synthetic_tiny_s0.txt").read_text().splitlines()
    ]
    assert any(lab != "0" for lab in labels)  # semantic labels reach the benchmark files
    q = scripts.run(
        "ovmap-query",
        out / "maps" / "synthetic_tiny_s0.npz",
        "a chair",
        *("--top-k", "3", "--out", tmp_path / "answer.png"),
        timeout=300,
    )
    assert "a chair" in q.stdout and (tmp_path / "answer.png").stat().st_size > 1000
