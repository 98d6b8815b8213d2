"""Configs read back from maps and run folders are data, never code.

A crafted map whose config chains ``_target_``s (``pathlib.Path.write_text`` ran a shell command
through the viewer's Hydra ``instantiate`` before) is refused, naming the file, by every reader:
``InstanceMap.load`` (so ``ovmap-query``, resumed runs and the viewer), the viewer's run config
(``config.yaml`` / ``.hydra/config.yaml``), and the dataset the viewer rebuilds. Each refusal is
a row of the bad-input matrix (category ``refused``); the allow-list itself is checked against
this project's own configs (every experiment's composed config passes: consistency with
``conf/``, not a fidelity claim).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import ovmap.query_cli
from ovmap.config import CONF_DIR, register_configs
from ovmap.config.readback import rebuild
from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.synthetic import SyntheticDataset
from ovmap.utils.readback import TARGETS, check_readback, resolved

CHANNELS = 4


def _crafted(marker: Path) -> dict:
    """The issue's exploit: a node that writes ``marker`` when Hydra instantiates it."""
    return {
        "_target_": "builtins.print",
        "_args_": [
            {
                "_target_": "pathlib.Path.write_text",
                "self": {"_target_": "pathlib.Path", "_args_": [str(marker)]},
                "data": "pwned",
            }
        ],
    }


def _tiny_dataset_node() -> dict:
    return {
        "_target_": "ovmap.synthetic.dataset.SyntheticDataset",
        "preset": "tiny",
        "seeds": [0],
        "preset_overrides": {"frames": 2},
    }


def _map(config: dict, features: bool = True) -> InstanceMap:
    n, k = 40, 2
    g = torch.Generator().manual_seed(0)
    feats = torch.nn.functional.normalize(torch.randn(k, CHANNELS, generator=g), dim=1)
    return InstanceMap(
        scene_name="synthetic_tiny_s0",
        points=torch.rand(n, 3, generator=g),
        colors=torch.zeros(n, 3, dtype=torch.uint8),
        point_instance=torch.arange(n) % k,
        scores=torch.ones(k),
        features=feats if features else None,
        config=config,
    )


def _save_raw(path: Path, imap: InstanceMap, config: object) -> Path:
    """Saves ``imap`` with ``config`` written verbatim as its ``config_json`` (as a crafted
    file would carry it: ``InstanceMap.save`` is not what an attacker uses)."""
    imap.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["config_json"] = np.array(json.dumps(config))
    np.savez_compressed(path, **arrays)
    return path


# --------------------------------------------------------------------------------------------
# the refused configs, one row each

M = "dataset"
REFUSED = {
    "foreign-dataset-target": ({M: {"_target_": "os.system", "command": "true"}}, "os.system"),
    "chained-targets": (None, "builtins.print"),  # _crafted(marker)
    "own-class-misplaced": (
        {M: {**_tiny_dataset_node(), "preset_overrides": _tiny_dataset_node()}},
        "dataset.preset_overrides._target_",
    ),
    "target-in-artefacts": (
        {M: {**_tiny_dataset_node(), "artefacts": {"_target_": "pathlib.Path.write_text"}}},
        "dataset.artefacts._target_",
    ),
    "target-in-a-list": (
        {M: {**_tiny_dataset_node(), "seeds": [{"_target_": "pathlib.Path"}]}},
        "dataset.seeds[0]._target_",
    ),
    "target-at-root": ({"_target_": "pathlib.Path", M: _tiny_dataset_node()}, "root"),
    "partial-key": ({M: {**_tiny_dataset_node(), "_partial_": True}}, "dataset._partial_"),
    "args-key": ({M: {**_tiny_dataset_node(), "_args_": ["x"]}}, "dataset._args_"),
    "resolver-interpolation": (
        {M: {**_tiny_dataset_node(), "preset": "${oc.env:HOME}"}},
        "oc.env:HOME",
    ),
    "nested-interpolation": (
        {M: {**_tiny_dataset_node(), "preset": "${${oc.env:X}}"}},
        "dataset.preset",
    ),
    "foreign-clip-loader": (
        {
            "embed": {
                "_target_": "ovmap.embed.stage.EmbedStage",
                "encoder": {"_target_": "torch.load"},
            }
        },
        "torch.load",
    ),
    "segmenter-target-as-dataset": (
        {M: {"_target_": "ovmap.segment2d.sam.SamSegmenter"}},
        "ovmap.segment2d.sam.SamSegmenter",
    ),
}


def _config_of(case: str, marker: Path) -> dict:
    config, _ = REFUSED[case]
    return {M: _crafted(marker)} if config is None else config


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_crafted_map_is_refused_naming_the_file(case, tmp_path, bad_input_matrix):
    row = f"readback-map-{case}"
    bad_input_matrix.attempted(row)
    marker = tmp_path / "marker"
    path = _save_raw(tmp_path / "crafted.npz", _map({}), _config_of(case, marker))
    with pytest.raises(InputError) as err:
        InstanceMap.load(path)
    text = str(err.value)
    assert str(path) in text and "refusing" in text, text
    assert REFUSED[case][1] in text, text
    assert not marker.exists()
    bad_input_matrix.passed(row, "refused")


def test_the_viewer_never_runs_a_crafted_map(tmp_path, bad_input_matrix):
    """The issue's reproduction: ``ovmap-view crafted.npz`` instantiated the map's dataset node."""
    from ovmap.view.source import ViewSource

    bad_input_matrix.attempted("readback-view-crafted-map")
    marker = tmp_path / "marker"
    path = _save_raw(tmp_path / "crafted.npz", _map({}), {M: _crafted(marker)})
    with pytest.raises(InputError, match="refusing") as err:
        ViewSource(path).load(path)
    assert str(path) in str(err.value)
    assert not marker.exists()
    bad_input_matrix.passed("readback-view-crafted-map", "refused")


def test_ovmap_query_refuses_a_crafted_map(tmp_path, capsys, bad_input_matrix):
    bad_input_matrix.attempted("readback-query-crafted-map")
    marker = tmp_path / "marker"
    path = _save_raw(tmp_path / "crafted.npz", _map({}), {M: _crafted(marker)})

    class Encoder:
        def encode_text(self, texts):
            return torch.ones(len(texts), CHANNELS) / math.sqrt(CHANNELS)

    code = ovmap.query_cli.main([str(path), "a chair"], encoder=Encoder())
    err = capsys.readouterr().err
    assert code == 2 and "ovmap-query: error: " in err and str(path) in err, err
    assert "Traceback" not in err and not marker.exists()
    bad_input_matrix.passed("readback-query-crafted-map", "refused")


def _run_folder(tmp_path: Path, config: object, name: str = "config.yaml") -> Path:
    """A run folder whose map carries no config and whose ``name`` holds ``config``."""
    run = tmp_path / "run"
    (run / "maps").mkdir(parents=True)
    _map({}, features=False).save(run / "maps" / "synthetic_tiny_s0.npz")
    cfg = run / name
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(yaml.safe_dump(config))
    return run


@pytest.mark.parametrize("name", ["config.yaml", ".hydra/config.yaml"])
def test_the_viewer_refuses_a_crafted_run_config(name, tmp_path, bad_input_matrix):
    from ovmap.view.source import ViewSource

    row = f"readback-view-run-{name.replace('/', '-').strip('.')}"
    bad_input_matrix.attempted(row)
    marker = tmp_path / "marker"
    run = _run_folder(tmp_path, {M: _crafted(marker)}, name)
    source = ViewSource(run)
    with pytest.raises(InputError, match="refusing") as err:
        source.load(source.files[0])
    assert str(run / name) in str(err.value) and not marker.exists()
    bad_input_matrix.passed(row, "refused")


def test_hydra_run_config_references_are_resolved(tmp_path, bad_input_matrix):
    """``.hydra/config.yaml`` keeps ``${device}``-style references: they are read back."""
    from ovmap.view.source import ViewSource

    bad_input_matrix.attempted("readback-view-hydra-references")
    config = {"device": "cpu", M: {**_tiny_dataset_node(), "preset": "${preset}"}, "preset": "tiny"}
    run = _run_folder(tmp_path, config, ".hydra/config.yaml")
    got = ViewSource(run).run_config()
    assert got[M]["preset"] == "tiny"
    view = ViewSource(run).load(run / "maps" / "synthetic_tiny_s0.npz")
    assert view.frames is not None and len(view.frames) == 2, view.note  # the dataset was rebuilt
    bad_input_matrix.passed("readback-view-hydra-references", "other")


@pytest.mark.parametrize(
    ("case", "node", "says"),
    [
        ("unknown-key", {**_tiny_dataset_node(), "presett": "tiny"}, "presett"),
        ("wrong-type", {**_tiny_dataset_node(), "seeds": "zero"}, "seeds"),
    ],
)
def test_a_rebuilt_node_must_fit_its_schema(case, node, says, tmp_path, bad_input_matrix):
    row = f"readback-schema-{case}"
    bad_input_matrix.attempted(row)
    where = tmp_path / "config.yaml"
    with pytest.raises(InputError) as err:
        rebuild({M: node}, M, where, what="the map's config")
    assert str(where) in str(err.value) and says in str(err.value), str(err.value)
    bad_input_matrix.passed(row, "clear")


def test_rebuild_builds_an_allowed_dataset():
    dataset = rebuild({M: _tiny_dataset_node()}, M, "x.yaml")
    assert isinstance(dataset, SyntheticDataset)
    assert dataset.scene_names() == ["synthetic_tiny_s0"]


def test_a_map_made_by_a_run_reads_back_and_rebuilds(tmp_path):
    """A real run's map: its config passes the checks and its dataset rebuilds (no false
    refusal of our own output)."""
    from ovmap.view.source import ViewSource

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["dataset.preset=tiny", "embed=clip"])
    config = OmegaConf.to_container(cfg, resolve=True)
    path = _map(config).save(tmp_path / "synthetic_tiny_s0.npz")
    assert InstanceMap.load(path).config == config
    view = ViewSource(path).load(path)
    assert view.frames is not None, view.note


# --------------------------------------------------------------------------------------------
# the allow-list against this project's own configs (consistency)


def _experiments() -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))


def _targets(node: object, where: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "_target_":
                out[where] = v
            else:
                out |= _targets(v, f"{where}.{k}" if where else k)
    return out


@pytest.mark.parametrize("experiment", [None, *_experiments()])
@pytest.mark.parametrize("config_name", ["config", "live"])
def test_every_composed_config_reads_back(experiment, config_name):
    """Every experiment's config (main job and live), with each option that adds a node
    (embed=clip, viz), passes ``check_readback``: our own outputs are never refused."""
    register_configs()
    overrides = ["embed=clip"] + ([f"experiment={experiment}"] if experiment else [])
    if config_name == "live":
        overrides.append("viz=rerun")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        try:
            cfg = compose(config_name=config_name, overrides=overrides)
        except Exception as exc:  # an experiment of the main job only
            pytest.skip(f"{experiment} does not compose with {config_name}: {exc}")
    config = OmegaConf.to_container(cfg, resolve=True)
    check_readback(config, "composed.yaml")
    for where, target in _targets(config).items():
        assert target in TARGETS[where], (where, target)


def test_every_registered_schema_target_is_allowed():
    """The allow-list names every target of the registered schemas, and nothing else."""
    from hydra.core.config_store import ConfigStore

    register_configs()
    registered = {
        e.node.get("_target_")
        for name, e in ConfigStore.instance().repo.items()
        if name.endswith("_schema.yaml") and OmegaConf.is_dict(e.node) and "_target_" in e.node
    }
    registered.discard(None)
    nested = {"ovmap.embed.clip.load_open_clip", "ovmap.embed.remask.load_point_masker"}
    nested |= {"ovmap.embed.simulated.SimulatedEncoder"}  # embed=simulated's encoder
    nested |= {"ovmap.ops.voxelmap.VoxelCloud", "ovmap.ops.tsdf.TSDFMesh"}  # live.cloud, live.mesh
    allowed = {t for targets in TARGETS.values() for t in targets}
    assert allowed == registered | nested


def test_resolved_refuses_a_dangling_reference(tmp_path):
    with pytest.raises(InputError, match="does not resolve"):
        resolved({"a": "${nowhere}"}, tmp_path / "c.yaml")


def test_check_readback_refuses_a_non_mapping(tmp_path):
    with pytest.raises(InputError, match="not a mapping"):
        check_readback(["x"], tmp_path / "c.yaml")


def test_ovmap_view_exits_on_a_crafted_map(tmp_path, capsys, bad_input_matrix):
    """``ovmap-view crafted.npz``: exit 2 naming the file, nothing run, the server closed."""
    import ovmap.view_cli

    bad_input_matrix.attempted("readback-view-cli-crafted-map")
    marker = tmp_path / "marker"
    path = _save_raw(tmp_path / "crafted.npz", _map({}), {M: _crafted(marker)})
    code = ovmap.view_cli.main([str(path), "--port", "0"], serve_for=0)
    err = capsys.readouterr().err
    assert code == 2 and "ovmap-view: error: " in err and str(path) in err, err
    assert "refusing" in err and not marker.exists()
    bad_input_matrix.passed("readback-view-cli-crafted-map", "refused")
