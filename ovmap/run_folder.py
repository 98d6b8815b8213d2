"""The run folder's bookkeeping: what its files describe, which scenes a resumed run trusts, and
what a run may delete.

A run folder holds ``config.yaml`` (the resolved config of every output in it), per scene the
map, benchmark files, PLY and picture, one manifest per scene (``manifests/<scene>.json``,
written last, listing every file of the scene with its size and SHA-1), and ``metrics.json``
(written only when a run completes). The rules:

- A folder holds the outputs of one config. A run whose config differs (in anything that changes
  a map; I/O flags and the choice of scenes do not) refuses to start and names the differences;
  ``force=true`` removes the other config's outputs first. A ``config.yaml`` beside no outputs
  (no manifest, map, PLY, picture, benchmark list or ``metrics.json``) describes nothing and is
  replaced. Hydra's own ``.hydra/`` and log file are never read.
- A resumed run trusts a scene only when its manifest was made by this config and every file it
  lists is there with its size and hash, including each mask file the benchmark list names, and
  lies inside the run folder or the benchmark folder.
- Before a scene is recomputed its manifest goes first, then its old files, so a killed run
  never leaves a scene that looks complete.
- **Deletion only inside what the run owns.** Every path a manifest lists is checked before
  anything of its scene is removed: resolved (``..``, symlinked folders; a symlink itself is
  removed, never its target), it must lie inside the run folder, or be one of the scene's own
  files (``<scene>.txt``, ``pred_mask/<scene>_<i>.txt``, ``gt/<scene>.txt``) in a benchmark
  folder whose scene this run folder owns; anything else is an ``InputError`` naming the manifest.
- **Who owns a shared benchmark folder.** A ``benchmark_dir`` outside the run folder may be shared
  (the shards of one split write into one), so ownership is per scene: before writing a scene's
  benchmark files a run writes ``<benchmark_dir>/.ovmap-owners/<scene>.txt`` holding its run
  folder's resolved path. A run refuses to write or delete a scene's benchmark files when that
  record names another run folder (the error names both), or when the scene has files there but
  no record (made by hand or by an older ovmap: nothing owns them). A copied run folder that
  shares its original's ``benchmark_dir`` is therefore refused, never deletes the original's
  files; ``force=true`` releases the records of the scenes it removes.
- **A failed run leaves the folder as it found it**, but for what it already completed: it
  removes the outputs of the scene it was writing (no manifest trusts them) and the ownership
  records it took for them, and its ``config.yaml`` when the folder had none before and the run
  recorded no scene (a recorded scene is valid for that config, so the config stays with it).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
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
OWNERS_DIR = ".ovmap-owners"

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
    "threads",
    "hydra",
)
"""Top-level config keys that change where and what is written, or how fast, never a scene's
map."""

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
        self._had_config = True  # whether config.yaml was there before this run (``start``)
        self._recorded: set[str] = set()  # scenes this run recorded
        self._open: set[str] = set()  # scenes this run forgot and has not recorded yet
        self._claimed: set[str] = set()  # scenes whose ownership record this run wrote

    # ----- paths -------------------------------------------------------------------------------
    def manifest_path(self, scene: str) -> Path:
        return self.root / MANIFEST_DIR / f"{scene}.json"

    def map_path(self, scene: str) -> Path:
        """Where the scene's map is saved (``save_maps``)."""
        return self.root / "maps" / f"{scene}.npz"

    def owner_path(self, scene: str) -> Path:
        """The record of which run folder owns the scene's files in the benchmark folder."""
        return self.bench_dir / OWNERS_DIR / f"{scene}.txt"

    def _rel(self, path: Path) -> str:
        path = Path(path)
        try:
            return str(path.resolve().relative_to(self.root.resolve()))
        except ValueError:
            return str(path.resolve())

    def _abs(self, name: str) -> Path:
        p = Path(name)
        return p if p.is_absolute() else self.root / p

    def _bench_inside(self) -> bool:
        """Whether the benchmark folder lies inside the run folder (the default)."""
        return _located(self.bench_dir).is_relative_to(self.root.resolve())

    # ----- the folder's config -----------------------------------------------------------------
    def start(self, cfg: DictConfig, force: bool) -> None:
        """Checks that the folder holds only this config's outputs (or clears them with
        ``force``), then writes ``config.yaml`` and removes a previous ``metrics.json``.

        Raises:
            InputError: naming the folder and the differing keys when it holds another
                config's outputs and ``force`` is false; naming a manifest that lists a path
                outside what the run owns, or the benchmark folder when another run folder
                owns its files (``force``; nothing is removed then).
        """
        key = config_key(cfg)
        self._had_config = (self.root / CONFIG_FILE).is_file()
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
        """Why the folder's outputs belong to another config, or "" when they do not (a
        ``config.yaml`` beside no outputs describes nothing)."""
        config = self.root / CONFIG_FILE
        new = OmegaConf.to_container(cfg, resolve=True)
        if config.is_file() and self._holds_outputs():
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

    def _holds_outputs(self) -> bool:
        """Whether the folder holds any output a run writes (Hydra's files are none)."""
        patterns = [f"{MANIFEST_DIR}/*.json", "maps/*.npz", "ply/*.ply", "pictures/*.png"]
        if self._bench_inside():
            bench = self.bench_dir.resolve().relative_to(self.root.resolve())
            patterns.append(f"{bench}/*.txt")
        return (self.root / METRICS_FILE).is_file() or any(
            next(self.root.glob(p), None) is not None for p in patterns
        )

    def clear(self) -> None:
        """Removes every output this folder's manifests and maps name, and its config/metrics.

        Every scene's paths are checked first (``forget``'s rule), so a refused path removes
        nothing at all.

        Raises:
            InputError: as ``forget``.
        """
        scenes = {p.stem for p in (self.root / MANIFEST_DIR).glob("*.json")}
        scenes |= {p.stem for p in (self.root / "maps").glob("*.npz")}
        doomed = {scene: self._doomed(scene) for scene in sorted(scenes)}
        (self.root / METRICS_FILE).unlink(missing_ok=True)
        for scene, paths in doomed.items():
            for p in paths:
                p.unlink(missing_ok=True)
            self._release(scene)
        (self.root / CONFIG_FILE).unlink(missing_ok=True)

    def finish(self, metrics: dict) -> None:
        """Writes ``metrics.json``: the run is complete."""
        write_json_atomic(self.root / METRICS_FILE, metrics)

    def abandon(self) -> None:
        """After a failed run: removes what it wrote that nothing trusts yet.

        The outputs of each scene it forgot and did not record (maps, PLY, picture, its
        benchmark files where this run owns them) and the ownership records it took for them;
        its ``config.yaml`` when the folder had none before and no scene was recorded. A
        failure here is logged, never raised over the run's own error.
        """
        try:
            for scene in sorted(self._open - self._recorded):
                for p in self._scene_files(scene):
                    p.unlink(missing_ok=True)
                if scene in self._claimed:
                    self._release(scene)
            if not self._recorded and not self._had_config:
                (self.root / CONFIG_FILE).unlink(missing_ok=True)
        except (OSError, InputError) as exc:
            log.warning("%s: could not remove this failed run's outputs: %s", self.root, exc)

    # ----- the benchmark folder's owners -------------------------------------------------------
    def _owner(self, scene: str) -> str | None:
        """The run folder the ownership record names (a resolved path), or None."""
        try:
            return self.owner_path(scene).read_text(encoding="utf-8").strip() or None
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError):
            return "<an unreadable record>"

    def _bench_scene_files(self, scene: str) -> list[Path]:
        """The scene's files present in the benchmark folder: list, mask files, GT."""
        bench = self.bench_dir
        found = [p for p in (bench / f"{scene}.txt", bench / "gt" / f"{scene}.txt") if p.exists()]
        if (bench / "pred_mask").is_dir():
            pattern = _mask_file_pattern(scene)
            found += sorted(p for p in (bench / "pred_mask").iterdir() if pattern.fullmatch(p.name))
        return found

    def check_bench(self, scene: str) -> None:
        """Raises unless this run may write and delete ``scene``'s benchmark files.

        Raises:
            InputError: naming the benchmark folder and both run folders when the ownership
                record names another one; or when the scene has files in a benchmark folder
                outside the run folder but no record.
        """
        me = str(self.root.resolve())
        owner = self._owner(scene)
        if owner is not None and owner != me:
            gone = "" if Path(owner).is_dir() else " (that folder is gone: remove the record "
            gone += f"{self.owner_path(scene)} to release it)" if gone else ""
            raise InputError(
                f"scene {scene}'s benchmark files here belong to the run folder {owner}{gone}, "
                f"not to this run folder {me}; rerun into that folder (hydra.run.dir, or the "
                "same hydra.sweep.dir for shards) or give this run its own benchmark_dir=...",
                path=self.bench_dir,
            )
        if owner is None and not self._bench_inside():
            left = self._bench_scene_files(scene)
            if left:
                raise InputError(
                    f"holds benchmark files of scene {scene} ({left[0].name}, ...) but no "
                    f"ownership record {OWNERS_DIR}/{scene}.txt, so no run folder owns them and "
                    "ovmap deletes none; move them away or give another benchmark_dir=...",
                    path=self.bench_dir,
                )

    def claim_bench(self, scene: str) -> None:
        """Makes this run folder the owner of ``scene``'s files in a benchmark folder outside
        it (``check_bench`` first); nothing for the run folder's own benchmark folder.

        Raises:
            InputError: as ``check_bench``.
        """
        self.check_bench(scene)
        if self._bench_inside() or self._owner(scene) is not None:
            return
        write_text_atomic(self.owner_path(scene), f"{self.root.resolve()}\n")
        self._claimed.add(scene)

    def _release(self, scene: str) -> None:
        """Removes the scene's ownership record when it names this run folder."""
        if self._owner(scene) == str(self.root.resolve()):
            self.owner_path(scene).unlink(missing_ok=True)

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
        root, bench = self.root.resolve(), _located(self.bench_dir)
        for name, record in data["files"].items():
            file = self._abs(name)
            if not isinstance(record, dict):
                return False, f"unreadable manifest {path.name}"
            where = _located(file)
            if not (where.is_relative_to(root) or where.is_relative_to(bench)):
                return False, f"{path.name} lists {file}, outside the run and benchmark folders"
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

    def _scene_files(self, scene: str) -> list[Path]:
        """The files a run writes for ``scene`` where it writes them (benchmark files only
        where this run may delete them)."""
        files = [
            self.map_path(scene),
            self.root / "ply" / f"{scene}.ply",
            self.root / "pictures" / f"{scene}.png",
        ]
        try:
            self.check_bench(scene)
        except InputError:
            return files
        return files + self._bench_scene_files(scene)

    def _doomed(self, scene: str) -> list[Path]:
        """What ``forget`` removes, each path checked (the module's deletion rule): the
        manifest, the files it lists, then the scene's benchmark files left by an unfinished
        run.

        Raises:
            InputError: naming the manifest when it lists a path outside what the run owns, or
                the benchmark folder (and both run folders) when its files of the scene are not
                this run folder's.
        """
        path = self.manifest_path(scene)
        data = self._read_manifest(path) if path.is_file() else {}
        listed = data.get("files", {})
        names = [str(n) for n in listed] if isinstance(listed, dict) else []
        root = self.root.resolve()
        outside = [n for n in names if not _located(self._abs(n)).is_relative_to(root)]
        left = self._bench_scene_files(scene)
        if outside or left:
            self.check_bench(scene)
        return [path, *(self._deletable(n, scene, path) for n in names), *left]

    def _deletable(self, name: str, scene: str, manifest: Path) -> Path:
        """Where a manifest entry lies once resolved, when the run may delete it there.

        Raises:
            InputError: naming the manifest when the entry is the run folder itself, a folder,
                a symlink pointing outside, or lies outside the run folder and is not one of
                the scene's own files in a benchmark folder this run folder owns.
        """
        where = _located(self._abs(name))
        root, bench = self.root.resolve(), _located(self.bench_dir)
        why = ""
        if not (where.is_relative_to(root) and where != root):
            own = where in {_located(p) for p in self._bench_names(scene)} or (
                where.parent == _located(bench / "pred_mask")
                and _mask_file_pattern(scene).fullmatch(where.name) is not None
            )
            owned = self._owner(scene) == str(root) or not os.path.lexists(where)
            if not (own and owned):
                why = (
                    f"outside the run folder {root} and not one of scene {scene}'s own files "
                    "in a benchmark folder it owns"
                )
        elif where.is_symlink():  # removing a link is harmless; one pointing out is tampering
            target = where.resolve()
            if not (target.is_relative_to(root) or target.is_relative_to(bench)):
                why = f"a symlink to {target}, outside the run folder {root}"
        elif where.is_dir():
            why = "a folder"
        if why:
            raise InputError(
                f"lists {name} ({why}); ovmap deletes only what a run wrote, so nothing of "
                f"scene {scene} was removed",
                path=manifest,
            )
        return where

    def _bench_names(self, scene: str) -> list[Path]:
        return [self.bench_dir / f"{scene}.txt", self.bench_dir / "gt" / f"{scene}.txt"]

    def forget(self, scene: str) -> None:
        """Removes ``scene``'s manifest, then the files it listed, then any benchmark list,
        mask and GT files of the scene left by an unfinished run; every path is checked
        before anything is removed (the module's deletion rule).

        Raises:
            InputError: naming the manifest when it lists a path outside what the run owns
                (nothing is removed), or the benchmark folder when another run folder owns
                the scene's files there.
        """
        for p in self._doomed(scene):
            p.unlink(missing_ok=True)
        self._open.add(scene)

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
        self._recorded.add(outputs.scene)


def _located(path: Path) -> Path:
    """Where ``path`` itself lies: its folder resolved (``..``, symlinked folders), its last
    component kept, so a symlink stands for itself, never for its target."""
    path = Path(path).absolute()
    if path.name in ("", ".", ".."):
        return path.resolve()
    return path.parent.resolve() / path.name


def listed_masks(list_path: Path) -> list[Path]:
    """The mask files a benchmark list names (first word of each line, relative to its folder)."""
    folder = list_path.parent
    return [folder / line.split()[0] for line in list_path.read_text().splitlines() if line.strip()]
