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


def _bad_value(c):
    """A value the constraint refuses: an unknown choice, or one past a bound (NaN if none)."""
    if c.choices is not None:
        return "not-a-choice"
    b = c.bounds
    for low in (b.ge, b.gt):
        if low is not None:
            return int(low) - 1 if c.number is int else float(low) - 1.0
    for high in (b.le, b.lt):
        if high is not None:
            return int(high) + 1 if c.number is int else float(high) + 1.0
    return None if c.number is int else float("nan")  # an int's kind is OmegaConf's to check


def _constrained_nodes(cfg, prefix=""):
    """(key, constraint) of every declared bound or choice in a composed config."""
    from ovmap.config import _CONSTRAINTS

    out = []
    for key in cfg:
        if OmegaConf.is_missing(cfg, key) or OmegaConf.is_interpolation(cfg, key):
            continue  # e.g. pipeline.depth: ${depth}, the node checked at its own key
        value = cfg[key]
        if OmegaConf.is_dict(value):
            out += _constrained_nodes(value, f"{prefix}{key}.")
    own, nested = _CONSTRAINTS.get(cfg.get("_target_"), ({}, {}))
    out += [(f"{prefix}{k}", c) for k, c in own.items() if k in cfg]
    for name, fields in nested.items():
        if name in cfg and OmegaConf.is_dict(cfg[name]):
            out += [(f"{prefix}{name}.{k}", c) for k, c in fields.items() if k in cfg[name]]
    return out


# one option of each group whose node declares bounds, and the live config's nodes
_CHECKED_OPTIONS = [
    ("config", "lift=unproject"),
    ("config", "lift=projection"),
    ("config", "merge=consensus"),
    ("config", "merge=sam3d"),
    ("config", "merge=maskclustering"),
    ("config", "embed=simulated"),
    ("config", "dataset=scannet"),
    ("config", "dataset=replica"),
    ("config", "dataset=folder"),
    ("config", "dataset=rosbag"),
    ("config", "segmenter=precomputed"),
    ("config", "segmenter=sam"),
    ("live", "experiment=live_no_prior"),
    ("live", "viz=rerun"),
]


@pytest.mark.parametrize("config_name, option", _CHECKED_OPTIONS)
def test_a_bad_value_fails_at_compose_naming_its_key(config_name, option):
    # Every bound and choice a constructor's signature declares is checked on the composed
    # config (check_composed), before anything is built, the message naming the full key.
    from ovmap.config import check_composed
    from ovmap.errors import InputError

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        base = compose(config_name=config_name, overrides=[option])
        check_composed(base)  # the defaults satisfy their own bounds
        keys = _constrained_nodes(base)
        assert keys, f"{option}: no declared bound found"
        for key, c in keys:
            bad = _bad_value(c)
            if bad is None:
                continue
            cfg = base.copy()
            OmegaConf.set_struct(cfg, False)
            OmegaConf.update(cfg, key, bad, force_add=True)
            with pytest.raises(InputError, match=rf"^{key} must be "):
                check_composed(cfg)


def test_every_declared_default_satisfies_its_bounds():
    # A signature whose default violates its own annotation would fail every run.
    import inspect

    from ovmap.config import _CONSTRAINTS
    from ovmap.utils.params import check_value

    assert len(_CONSTRAINTS) >= 25
    for path, (own, _) in _CONSTRAINTS.items():
        module, _, name = path.rpartition(".")
        target = getattr(__import__(module, fromlist=[name]), name)
        params = inspect.signature(target).parameters
        for key, c in own.items():
            default = params[key].default
            if default is not inspect.Parameter.empty:
                check_value(f"{path}.{key}", c, default)


def test_the_live_node_is_checked_at_open():
    from ovmap.config import check_fields_of
    from ovmap.errors import InputError
    from ovmap.live.settings import LiveSettings
    from ovmap.utils.params import constraints_of

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for override, message in [
            ("live.snapshot_every=-1", "live.snapshot_every must be an int >= 0; got -1"),
            ("live.top_k=0", "live.top_k must be an int >= 1; got 0"),
            ("live.carry_distance=0", "live.carry_distance must be > 0 metres; got 0.0"),
        ]:
            cfg = compose(config_name="live", overrides=[override])
            with pytest.raises(InputError, match=f"^{message}$"):
                check_fields_of(cfg.live, constraints_of(LiveSettings), "live")
