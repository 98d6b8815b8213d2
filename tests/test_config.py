"""Every config option composes against its schema and instantiates; typos fail at compose time."""

import shutil
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from ovmap.config import CONF_DIR, register_configs, schema_of
from ovmap.synthetic import SimulatedSegmenter

register_configs()


def _compose(overrides=()):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def _options(group):
    return sorted(p.stem for p in (Path(CONF_DIR) / group).glob("*.yaml"))


@pytest.mark.parametrize(
    "group",
    [
        "dataset",
        "segmenter",
        "depth",
        "lift",
        "merge",
        "superpoints",
        "vote",
        "postprocess",
        "pipeline",
        "embed",
        "eval",
    ],
)
def test_every_group_option_composes_and_instantiates(group):
    for option in _options(group):
        overrides = [f"{group}={option}"]
        if group != "dataset" or option == "synthetic":
            overrides.append("dataset.preset=tiny")
        if group == "segmenter" and option == "sam":  # no checkpoint here: a random-weight model
            overrides.append("segmenter.random_weights=true")
        if group == "pipeline" and option in ("sam3d", "maskclustering"):  # their own merges
            overrides.append(f"merge={option}")
        if group == "embed" and option == "clip":  # random weights: nothing to download
            overrides += ["embed.encoder.model=ViT-B-32", "embed.encoder.pretrained=null"]
        cfg = _compose(overrides)
        node = cfg[group]
        if group == "dataset" and option != "synthetic":
            # Real datasets need files: their loaders are instantiated in tests/data/.
            assert node._target_.startswith("ovmap.data.")
            continue
        if "_target_" in node:
            assert instantiate(node) is not None


@pytest.mark.parametrize("experiment", _options("experiment"))
def test_every_experiment_composes(experiment):
    cfg = _compose([f"experiment={experiment}"])
    instantiate(cfg.pipeline)


def test_typo_and_wrong_type_fail_at_compose():
    # A typo'd key in an option or experiment YAML is merged into the schema and rejected.
    schema = OmegaConf.structured(schema_of(SimulatedSegmenter))
    with pytest.raises(ConfigKeyError, match="nosie"):
        OmegaConf.merge(schema, {"nosie": 0.5})
    with pytest.raises(ValidationError):
        OmegaConf.merge(schema, {"noise": "lots"})
    with pytest.raises(ConfigCompositionException) as e:
        _compose(["lift.depth_tolerance=three"])
    assert isinstance(e.value.__cause__, ValidationError)
    with pytest.raises(ConfigCompositionException):
        _compose(["dataset.artefacts.reflective_holes=maybe"])


def test_defaults_are_the_demo():
    cfg = _compose()
    assert cfg.dataset.preset == "default" and cfg.segmenter.noise == 1.0
    assert cfg.eval.benchmark == "class_agnostic" and cfg.eval.uniform_scores


@pytest.mark.parametrize("sweep", _options("sweep"))
def test_every_sweep_composes_as_a_multirun(sweep):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(
            "config", ["experiment=ovmap_paper", f"sweep={sweep}"], return_hydra_config=True
        )
    assert str(cfg.hydra.mode) == "RunMode.MULTIRUN"
    params = dict(cfg.hydra.sweeper.params)
    assert params, f"sweep {sweep} sweeps nothing"
    for key, values in params.items():
        for value in str(values).split(","):  # every swept value composes and instantiates
            one = _compose(["experiment=ovmap_paper", f"{key}={value}"])
            instantiate(one.pipeline)


def test_a_typo_in_an_option_yaml_fails_at_compose(tmp_path):
    # The option YAML's defaults list, not only schema_of, puts the schema under it.
    conf = tmp_path / "conf"
    shutil.copytree(CONF_DIR, conf)
    ovmap_yaml = conf / "merge" / "ovmap.yaml"
    ovmap_yaml.write_text(ovmap_yaml.read_text() + "treshold: 0.5\n")
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        with pytest.raises(ConfigCompositionException, match="'treshold' not in 'MergeStageConf'"):
            compose(config_name="config")


def test_schemas_are_no_group_options():
    with pytest.raises(ConfigCompositionException, match="merge_schema"):
        _compose(["merge=merge_schema"])


def _help_groups(help_text: str) -> dict[str, list[str]]:
    """``group: a, b`` lines of the ``== Configuration groups ==`` section of ``--help``."""
    section = help_text.split("== Configuration groups ==")[1].split("== Config ==")[0]
    groups = {}
    for line in section.splitlines():
        if ": " in line and not line.startswith("Compose"):
            group, options = line.split(": ", 1)
            groups[group] = options.split(", ")
    return groups


def test_help_lists_each_groups_real_options_only(scripts):
    out = scripts.run("ovmap", "--help", timeout=120).stdout
    assert "_schema" not in out
    groups = sorted(p.name for p in Path(CONF_DIR).iterdir() if p.is_dir())
    assert _help_groups(out) == {g: _options(g) for g in groups}


def test_option_files_hold_only_what_differs_from_the_signature():
    # A setting is declared once, in its constructor's signature (the schema): an option file
    # that restates a default would keep it when the signature changes.
    import re

    import yaml
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    repeated = []
    for path in sorted(Path(CONF_DIR).glob("*/*.yaml")):
        text = path.read_text()
        schema = re.search(r"- /(\w+_schema)@_here_", text)
        if schema is None:
            continue
        defaults = OmegaConf.to_container(store.load(f"{schema.group(1)}.yaml").node)
        values = yaml.safe_load(text) or {}
        repeated += [
            f"{path.relative_to(CONF_DIR)}: {key}"
            for key, value in values.items()
            if key != "defaults" and key in defaults and defaults[key] == value
        ]
    assert not repeated, "option files restating the signature's default:\n" + "\n".join(repeated)
