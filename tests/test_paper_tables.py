"""experiments/paper_tables.py on tiny datasets written in ScanNet and Replica format."""

import csv
import importlib.util
from pathlib import Path

import pytest

from ovmap.map import InstanceMap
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
    ours = {r["model"]: r for r in rows[-5:]}
    assert list(ours) == [
        "OV-MAP, the paper's pipeline (this run)",
        "OV-MAP, the released settings (this run)",
        "SAM3D as released (this run)",
        "MaskClustering as released (this run)",
        "ovmap_plus (this run)",
    ]
    assert rows[-6]["model"] == "OV-MAP (paper)" and rows[-6]["ap"] == "11.90"
    assert all(0.0 <= float(r["ap25"]) <= 100.0 for r in ours.values())
    # five different runs (random CLIP weights: their APs say nothing, their maps differ), and
    # SAM3D's and MaskClustering's instances get features (their maps have no best view: top-k
    # views and the representative masks, see runs())
    maps = [
        InstanceMap.load(next((out / f"table1_run{i}" / "maps").glob("*.npz"))) for i in range(5)
    ]
    assert len({(m.num_instances, m.point_instance.sum().item()) for m in maps}) == 5
    assert (maps[2].features.norm(dim=1) > 0).all() and (maps[3].features.norm(dim=1) > 0).all()
    assert "| head (AP) |" in (out / "table1.md").read_text()
    argv = ["3", "--root", str(root), "--out", str(out)]
    argv += ["--experiments", "ovmap_plus", "--", *extra]  # the others: composed below
    assert paper_tables.main(argv) == 0
    names = [r["model"] for r in _rows(out, 3)]
    assert names[-3:] == [
        f"ovmap_plus: {mode} depth (this run)" for mode in ("raw", "synthetic", "supplemented")
    ]


def test_every_row_of_tables_1_and_3_composes_with_its_depth():
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    rows = paper_tables.runs(3, list(paper_tables.EXPERIMENTS))
    assert len(rows) == 3 * len(paper_tables.EXPERIMENTS) == 15
    for name, overrides in {**paper_tables.runs(1, list(paper_tables.EXPERIMENTS)), **rows}.items():
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", [*overrides, "dataset.root=/nowhere"])
        assert cfg.eval.benchmark == "scannet200" and cfg.embed.encoder is not None, name
        if "depth (this run)" in name:
            assert cfg.depth.mode == name.split(": ")[1].split()[0], name
        if name.startswith("SAM3D"):
            assert cfg.embed.views == "topk" and cfg.pipeline._target_.endswith("SAM3DPipeline")
        if name.startswith("MaskClustering"):
            assert cfg.embed.views == "masks"
            assert cfg.pipeline._target_.endswith("MaskClusteringPipeline")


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


@pytest.mark.slow
def test_table_1_simulated_on_the_tiny_scene(tmp_path, capsys, monkeypatch):
    rows = {k: v for i, (k, v) in enumerate(paper_tables.SIMULATED.items()) if i in (1, 3)}
    monkeypatch.setattr(paper_tables, "SIMULATED", rows)  # two rows: every one composes below
    out = tmp_path / "simulated"
    extra = ["dataset.preset=tiny", "segmenter.noise=0", "pictures=false", "save_maps=false"]
    argv = ["1", "--simulated", "--seeds", "0", "--out", str(out), "--", *extra]
    assert paper_tables.main(argv) == 0
    text = (out / "table1.md").read_text()
    assert "OV-MAP (paper) | 11.9 |" in text and "not CLIP" in text
    table = list(csv.reader((out / "table1.csv").read_text().splitlines()))[1:]
    ours = [r for r in table if r[0].endswith("(simulated)")]
    assert [r[0].removesuffix(" (simulated)") for r in ours] == list(rows)
    for row in ours:  # AP, AP50, AP25, head, common measured (the tiny scene has no tail class)
        assert all(0.0 <= float(v) <= 100.0 for v in row[1:6]), row
        assert float(row[1]) > 30.0, row  # perfect masks: most objects labelled right
    assert "rows marked (simulated)" in capsys.readouterr().out.lower()


def test_every_simulated_row_composes():
    from hydra import compose, initialize_config_dir

    from ovmap.config import CONF_DIR, register_configs

    register_configs()
    for name, overrides in paper_tables.simulated_runs(["dataset.preset=tiny"]).items():
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("config", overrides)
        assert cfg.embed.encoder._target_ == "ovmap.embed.simulated.SimulatedEncoder", name
        assert cfg.eval.benchmark == "scannet200", name


def test_simulated_needs_no_root_and_refuses_one(tmp_path):
    with pytest.raises(SystemExit):
        paper_tables.main(["1", "--simulated", "--root", str(tmp_path)])
    with pytest.raises(SystemExit):
        paper_tables.main(["2", "--simulated"])
    with pytest.raises(SystemExit):
        paper_tables.main(["1"])
