"""The prepared GPU check (scripts/gpu_check.py) runs end to end on a simulated GPU, so the one
device run a session gets does not fail on the script itself."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ovmap.testing import PIPELINE_VARIANTS

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.py"


@pytest.mark.slow
def test_gpu_check_script_passes_on_fake_cuda(tmp_path):
    root = tmp_path / "scannet"
    for args in (
        ["--write-scene", str(root)],
        ["--root", str(root), "--out", str(tmp_path), "--fake-cuda"],
    ):
        proc = subprocess.run(
            [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=600
        )
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["ok"] and report["gpu"] == "fake_cuda"
    rows = {r["variant"]: r for r in report["pipeline"]}
    assert len(rows) == len(PIPELINE_VARIANTS) and all(r["same_instances"] for r in rows.values())
    assert rows["default"]["cuda_ap"]["ap50"] > 0.3
    assert rows["experiment=ovmap_paper"]["cuda_ap"]["ap50"] > 0.3
    assert "all checks passed" in proc.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_gpu_check_without_gpu_says_so(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--root", str(tmp_path), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and "no CUDA GPU visible" in proc.stdout


def test_the_job_imports_without_open3d_and_torch_scatter():
    # The GPU image has neither: configs, the ScanNet loader and the pipeline must not need them.
    code = (
        "import sys; sys.modules['open3d'] = None; sys.modules['torch_scatter'] = None\n"
        "import ovmap.run, ovmap.data.scannet, ovmap.synthetic, ovmap.embed.stage\n"
        "from ovmap.config import register_configs; register_configs()\n"
        "from ovmap.ops.scatter import HAS_TORCH_SCATTER; assert not HAS_TORCH_SCATTER\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
