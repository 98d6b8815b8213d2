"""The run folder's bookkeeping: what its files describe, and which scenes a resumed run trusts.

A run folder holds ``config.yaml`` (the resolved config of every output in it), per scene the
map, benchmark files, PLY and picture, one manifest per scene (``manifests/<scene>.json``,
written last, listing every file of the scene with its size and SHA-1), and ``metrics.json``
(written only when a run completes). The rules:

- A folder holds the outputs of one config. A run whose config differs (in anything that changes
  a map; I/O flags and the choice of scenes do not) refuses to start and names the differences;
  ``force=true`` removes the other config's outputs first.
- A resumed run trusts a scene only when its manifest was made by this config and every file it
  lists is there with its size and hash, including each mask file the benchmark list names.
- Before a scene is recomputed its manifest goes first, then its old files, so a killed run
  never leaves a scene that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ovmap.errors import InputError
from ovmap.map import InstanceMap
from ovmap.utils.io import write_json_atomic, write_text_atomic

log = logging.getLogger("ovmap")

MANIFEST_DIR = "manifests"
MANIFEST_FORMAT = 1
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.json"

IO_KEYS = (
    "save_maps",
    "pictures",
    "export_benchmark",
    "export_ply",
    "force",
    "shard",
    "num_shards",
    "cache_dir",
    "benchmark_dir",
    "hydra",
)
"""Top-level config keys that change where and what is written, never a scene's map."""

SELECTION_KEYS = ("scenes", "split", "seeds")
"""``dataset`` keys that choose which scenes run, never what one scene's map is."""


def map_config(cfg: DictConfig | dict) -> dict:
    """The part of a config that changes a scene's instance map (resolved, as plain data)."""
    resolved = (
        OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    )
    core = {k: v for k, v in resolved.items() if k not in IO_KEYS}
    if isinstance(core.get("dataset"), dict):
        core["dataset"] = {k: v for k, v in core["dataset"].items() if k not in SELECTION_KEYS}
    return core


def config_key(cfg: DictConfig | dict) -> str:
    """A hash of everything in the config that changes a scene's instance map."""
    core = map_config(cfg)
    return hashlib.sha1(json.dumps(core, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _flatten(obj: object, prefix: str = "") -> dict[str, object]:
    if isinstance(obj, dict):
        out: dict[str, object] = {}
        for k, v in obj.items():
            out |= _flatten(v, f"{prefix}{k}.")
        return out or {prefix.rstrip("."): {}}
    return {prefix.rstrip("."): obj}


def config_differences(old: dict, new: dict, limit: int = 6) -> str:
    """``key: old → new`` for the map-changing keys that differ (at most ``limit``)."""
    a, b = _flatten(map_config(old)), _flatten(map_config(new))
    keys = sorted(k for k in a.keys() | b.keys() if a.get(k, "<unset>") != b.get(k, "<unset>"))
    shown = [f"{k}: {a.get(k, '<unset>')} → {b.get(k, '<unset>')}" for k in keys[:limit]]
    more = f" and {len(keys) - limit} more" if len(keys) > limit else ""
    return "; ".join(shown) + more


def sha1_of(path: Path) -> str:
    """The SHA-1 of a file's bytes (hex)."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _mask_file_pattern(scene: str) -> re.Pattern:
    """``<scene>_<digits>.txt``, the names ``eval.io.write_predictions`` gives a scene's masks."""
    return re.compile(rf"{re.escape(scene)}_\d+\.txt")


@dataclass
class SceneOutputs:
    """The files one scene's run wrote, by kind (``map``, ``benchmark``, ``gt``, ``ply``,
    ``picture``), plus the mask files the benchmark list names (``masks``)."""

    scene: str
    kinds: dict[str, Path] = field(default_factory=dict)
    masks: list[Path] = field(default_factory=list)

    def files(self) -> list[Path]:
        return [*self.kinds.values(), *self.masks]


class RunFolder:
    """One run folder: its config, metrics and per-scene manifests.

    Args:
        root: the run folder.
        bench_dir: where benchmark files go (``<root>/benchmark`` or ``benchmark_dir``).
    """

    def __init__(self, root: str | Path, bench_dir: str | Path):
        self.root = Path(root)
        self.bench_dir = Path(bench_dir)

    # ----- paths -------------------------------------------------------------------------------
    def manifest_path(self, scene: str) -> Path:
        return self.root / MANIFEST_DIR / f"{scene}.json"

    def map_path(self, scene: str) -> Path:
        """Where the scene's map is saved (``save_maps``)."""
        return self.root / "maps" / f"{scene}.npz"

    def _rel(self, path: Path) -> str:
        path = Path(path)
        try:
            return str(path.resolve().relative_to(self.root.resolve()))
        except ValueError:
            return str(path.resolve())

    def _abs(self, name: str) -> Path:
        p = Path(name)
        return p if p.is_absolute() else self.root / p

    # ----- the folder's config -----------------------------------------------------------------
    def start(self, cfg: DictConfig, force: bool) -> None:
        """Checks that the folder holds only this config's outputs (or clears them with
        ``force``), then writes ``config.yaml`` and removes a previous ``metrics.json``.

        Raises:
            InputError: naming the folder and the differing keys when it holds another
                config's outputs and ``force`` is false.
        """
        key = config_key(cfg)
        others = self._other_configs(cfg, key)
        if others:
            if not force:
                raise InputError(
                    f"this run folder holds the outputs of another config ({others}); give "
                    "another folder (hydra.run.dir=...) or force=true to replace them",
                    path=self.root,
                )
            log.info("%s: force=true: removing the outputs of another config", self.root)
            self.clear()
        (self.root / METRICS_FILE).unlink(missing_ok=True)
        write_text_atomic(self.root / CONFIG_FILE, OmegaConf.to_yaml(cfg, resolve=True))

    def _other_configs(self, cfg: DictConfig, key: str) -> str:
        """Why the folder's outputs belong to another config, or "" when they do not."""
        config = self.root / CONFIG_FILE
        new = OmegaConf.to_container(cfg, resolve=True)
        if config.is_file():
            try:
                old = OmegaConf.to_container(OmegaConf.load(config), resolve=False)
            except Exception as exc:  # any YAML/OmegaConf failure: unreadable
                return f"its {CONFIG_FILE} is unreadable: {exc}"
            if isinstance(old, dict) and config_key(old) != key:
                return config_differences(old, new) or f"{CONFIG_FILE} differs"
        stale = [
            p.stem
            for p in sorted((self.root / MANIFEST_DIR).glob("*.json"))
            if self._read_manifest(p).get("config_key") not in (key, None)
        ]
        if stale:
            return f"scenes {', '.join(stale[:5])} were made with config key ≠ {key}"
        return ""

    def clear(self) -> None:
        """Removes every output this folder's manifests and maps name, and its config/metrics."""
        (self.root / METRICS_FILE).unlink(missing_ok=True)
        scenes = {p.stem for p in (self.root / MANIFEST_DIR).glob("*.json")}
        scenes |= {p.stem for p in (self.root / "maps").glob("*.npz")}
        for scene in sorted(scenes):
            self.forget(scene)
        (self.root / CONFIG_FILE).unlink(missing_ok=True)

    def finish(self, metrics: dict) -> None:
        """Writes ``metrics.json``: the run is complete."""
        write_json_atomic(self.root / METRICS_FILE, metrics)

    # ----- scenes ------------------------------------------------------------------------------
    def _read_manifest(self, path: Path) -> dict:
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return {}
        return data if isinstance(data, dict) else {}

    def trusted(self, scene: str, key: str, kinds: list[str]) -> tuple[bool, str]:
        """Whether ``scene``'s outputs are complete for config ``key``, and why not.

        Args:
            scene: the scene name.
            key: this run's config key.
            kinds: the kinds of output this run needs (``map``, ``benchmark``, ...).
        """
        path = self.manifest_path(scene)
        if not path.is_file():
            return False, "no manifest (never finished)"
        data = self._read_manifest(path)
        if data.get("format") != MANIFEST_FORMAT or not isinstance(data.get("files"), dict):
            return False, f"unreadable manifest {path.name}"
        if data.get("config_key") != key:
            return False, "made by another config"
        missing = [k for k in kinds if k not in data.get("kinds", {})]
        if missing:
            return False, f"this run also wants {', '.join(missing)}"
        for name, record in data["files"].items():
            file = self._abs(name)
            if not file.is_file():
                return False, f"{file} is missing"
            if file.stat().st_size != record.get("size"):
                return False, f"{file} changed size"
            if sha1_of(file) != record.get("sha1"):
                return False, f"{file} changed"
        return True, ""

    def trusted_map(self, scene: str, key: str, kinds: list[str]) -> InstanceMap | None:
        """The saved map of a scene whose outputs config ``key`` finished (``trusted``), else
        None, logging why when the scene left a manifest or a map behind."""
        ok, why = self.trusted(scene, key, kinds)
        if not ok:
            if self.manifest_path(scene).is_file() or self.map_path(scene).is_file():
                log.info("%s: saved outputs not trusted (%s); recomputing", scene, why)
            return None
        try:
            return InstanceMap.load(self.map_path(scene))
        except InputError as exc:
            log.warning("%s: unreadable saved map (%s); recomputing", scene, exc)
            return None

    def forget(self, scene: str) -> None:
        """Removes ``scene``'s manifest, then the files it listed, then any benchmark list and
        mask files of the scene left by an unfinished run."""
        path = self.manifest_path(scene)
        data = self._read_manifest(path) if path.is_file() else {}
        path.unlink(missing_ok=True)
        for name in data.get("files", {}):
            self._abs(name).unlink(missing_ok=True)
        (self.bench_dir / f"{scene}.txt").unlink(missing_ok=True)
        masks = self.bench_dir / "pred_mask"
        if masks.is_dir():
            pattern = _mask_file_pattern(scene)
            for p in masks.iterdir():
                if pattern.fullmatch(p.name):
                    p.unlink()

    def record(self, outputs: SceneOutputs, key: str) -> None:
        """Writes ``outputs``' manifest, after every file it lists is in place."""
        files = {}
        for file in outputs.files():
            files[self._rel(file)] = {"size": file.stat().st_size, "sha1": sha1_of(file)}
        write_json_atomic(
            self.manifest_path(outputs.scene),
            {
                "format": MANIFEST_FORMAT,
                "scene": outputs.scene,
                "config_key": key,
                "kinds": {k: self._rel(p) for k, p in outputs.kinds.items()},
                "files": files,
            },
        )


def listed_masks(list_path: Path) -> list[Path]:
    """The mask files a benchmark list names (first word of each line, relative to its folder)."""
    folder = list_path.parent
    return [folder / line.split()[0] for line in list_path.read_text().splitlines() if line.strip()]
