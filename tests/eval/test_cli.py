"""End-to-end tests of the ``ovmap-eval`` command on benchmark-format folders built in tmp_path."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval.cli import main
from eval.io import write_ids_txt, write_predictions

CHAIR, TABLE = 2, 4
REPO = Path(__file__).resolve().parents[2]


def _write_dataset(root: Path, predicted=("scene0000_00", "scene0001_00")):
    """Two scenes with one chair and one table each; perfect predictions for ``predicted``."""
    gt_dir, pred_dir = root / "gt", root / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt = np.repeat([0, CHAIR * 1000 + 1, TABLE * 1000 + 2], [50, 200, 300])
    for name in ("scene0000_00", "scene0001_00"):
        write_ids_txt(gt_dir / f"{name}.txt", gt)
        if name in predicted:
            masks = np.array([gt == CHAIR * 1000 + 1, gt == TABLE * 1000 + 2])
            write_predictions(pred_dir, name, masks, [CHAIR, TABLE], [0.9, 0.8])
    return gt_dir, pred_dir


def _args(gt_dir, pred_dir, *extra):
    return ["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), *extra]


def test_cli_writes_metrics_json(tmp_path, capsys):
    gt_dir, pred_dir = _write_dataset(tmp_path)
    out = tmp_path / "run" / "metrics.json"
    out.parent.mkdir()
    assert main(_args(gt_dir, pred_dir, "--benchmark", "scannet200", "--out", str(out))) == 0
    metrics = json.loads(out.read_text())
    for key in ("ap", "ap50", "ap25", "head", "common", "tail", "per_class"):
        assert key in metrics
    assert metrics["ap"] == metrics["ap50"] == metrics["ap25"] == 1.0
    assert metrics["num_scenes"] == 2 and metrics["per_class"]["chair"]["ap"] == 1.0
    captured = capsys.readouterr()
    assert "chair" in captured.out and "100.0" in captured.out
    assert captured.err == ""
    assert [p.name for p in out.parent.iterdir()] == ["metrics.json"]  # no temp file left


def test_cli_class_agnostic_on_replica_base(tmp_path, capsys):
    gt_dir, pred_dir = _write_dataset(tmp_path)
    code = main(
        _args(gt_dir, pred_dir, "--benchmark", "class_agnostic", "--agnostic-base", "scannet200")
    )
    assert code == 0 and "class_agnostic (scannet200)" in capsys.readouterr().out


def test_missing_prediction_file_warns_and_counts_as_no_predictions(tmp_path, capsys):
    gt_dir, pred_dir = _write_dataset(tmp_path, predicted=("scene0000_00",))
    out = tmp_path / "metrics.json"
    assert main(_args(gt_dir, pred_dir, "--benchmark", "scannet200", "--out", str(out))) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ovmap-eval: warning: 1 of 2 GT scenes")
    assert "scene0001_00" in err
    metrics = json.loads(out.read_text())
    assert metrics["num_scenes"] == 2
    assert metrics["ap"] == pytest.approx(0.5 * (1 + 1) / 2)  # R = 1/2, P = 1 per class


@pytest.mark.parametrize(
    ("breakage", "match"),
    [
        ("short_mask", "scene0000_00_001.txt: mask file has 299 lines but the GT mesh has 550"),
        ("bad_line", "scene0001_00.txt: line 1: expected '<mask path> <label id> <score>'"),
        ("no_gt_dir", "GT folder does not exist"),
        ("empty_gt_dir", "GT folder has no <scene>.txt files"),
    ],
)
def test_bad_input_exits_2_with_a_clear_message(tmp_path, capsys, breakage, match):
    gt_dir, pred_dir = _write_dataset(tmp_path)
    if breakage == "short_mask":
        mask = pred_dir / "pred_mask" / "scene0000_00_001.txt"
        mask.write_text("0\n" * 299)
    elif breakage == "bad_line":
        (pred_dir / "scene0001_00.txt").write_text("pred_mask/scene0001_00_000.txt 2\n")
    elif breakage == "no_gt_dir":
        gt_dir = tmp_path / "nowhere"
    else:
        for path in gt_dir.iterdir():
            path.unlink()
    assert main(_args(gt_dir, pred_dir, "--benchmark", "scannet200")) == 2
    err = capsys.readouterr().err
    assert err.startswith("ovmap-eval: error: ") and match in err
    assert "Traceback" not in err


def test_unknown_benchmark_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(_args(tmp_path, tmp_path, "--benchmark", "scannet"))
    assert info.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_python_dash_m_eval_runs(tmp_path):
    gt_dir, pred_dir = _write_dataset(tmp_path, predicted=("scene0000_00",))
    proc = subprocess.run(
        [sys.executable, "-m", "eval", *_args(gt_dir, pred_dir, "--benchmark", "replica")],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "replica: 2 scenes" in proc.stdout and "scene0001_00" in proc.stderr


def test_eval_imports_neither_ovmap_nor_torch():
    code = (
        "import sys, eval, eval.cli, eval.io; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'ovmap', 'torch'}))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert proc.stdout.strip() == "[]"
