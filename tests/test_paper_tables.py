"""experiments/paper_tables.py on tiny datasets written in ScanNet and Replica format."""

import csv
import importlib.util
from pathlib import Path

import pytest

from ovmap.segment2d import write_masks2d
from ovmap.synthetic import SimulatedSegmenter, make_synthetic_scene
from ovmap.testing import write_replica_scene, write_scannet_scene

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location(
    "paper_tables", ROOT / "experiments" / "paper_tables.py"
)
paper_tables = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(paper_tables)

CLIP = [
    "embed.encoder.model=ViT-B-32",
    "embed.encoder.pretrained=null",
    "pictures=false",
    "segmenter=precomputed",
    "dataset.frame_stride=1",
]


@pytest.fixture(scope="module")
def tiny():
    scene = make_synthetic_scene("tiny", seed=0)
    return scene


def _masks(scene, folder, name_of):
    seg = SimulatedSegmenter(noise=0.0)
    for i in range(len(scene.frames)):
        frame = scene.frames[i]
        write_masks2d(folder, name_of(i, frame), seg(frame))


def _rows(out: Path, table: int):
    with open(out / f"table{table}.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_tables_1_and_3_on_scannet_format(tiny, tmp_path):
    root = tmp_path / "scannet"
    folder = write_scannet_scene(tiny, root)
    _masks(tiny, folder / "masks2d", lambda i, f: str(f.index))
    extra = [*CLIP, f"dataset.scenes=[{tiny.name}]", "dataset.split=null"]
    out = tmp_path / "out"
    assert paper_tables.main(["1", "--root", str(root), "--out", str(out), "--", *extra]) == 0
    rows = _rows(out, 1)
    assert [r["model"] for r in rows][-1] == "ovmap (this run)"
    assert rows[-2]["ap"] == "11.90" and float(rows[-1]["ap25"]) >= 0.0
    assert "| head (AP) |" in (out / "table1.md").read_text()
    assert paper_tables.main(["3", "--root", str(root), "--out", str(out), "--", *extra]) == 0
    names = [r["model"] for r in _rows(out, 3)]
    assert names[-3:] == [
        "Raw depth (this run)",
        "Synthetic depth (this run)",
        "Supplemented depth (this run)",
    ]


@pytest.mark.slow
def test_table_2_on_replica_format(tiny, tmp_path):
    root = tmp_path / "replica"
    folder = write_replica_scene(tiny, root, name="office0")
    _masks(tiny, folder / "masks2d", lambda i, f: f"frame{i:06d}")
    K = tiny.frames[0].K
    h, w = tiny.frames[0].image_size
    extra = [
        *CLIP,
        f"dataset.width={w}",
        f"dataset.height={h}",
        f"dataset.fx={float(K[0, 0])}",
        f"dataset.fy={float(K[1, 1])}",
        f"dataset.cx={float(K[0, 2])}",
        f"dataset.cy={float(K[1, 2])}",
    ]
    out = tmp_path / "out"
    assert paper_tables.main(["2", "--root", str(root), "--out", str(out), "--", *extra]) == 0
    rows = _rows(out, 2)
    assert rows[-1]["model"] == "ovmap (this run)" and rows[-2]["ap50"] == "19.60"
