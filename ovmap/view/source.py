"""What ``ovmap-view PATH`` shows: a run folder, one map file or a live run's snapshot folder,
with the scene each map was made from (ground truth, frames) loaded from the map's own config."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import yaml

from eval.benchmarks import AGNOSTIC_BASES
from ovmap.compare import agnostic_base
from ovmap.config.readback import rebuild
from ovmap.errors import InputError, OvmapError
from ovmap.live.folder import LATEST
from ovmap.live.mapper import gt_on
from ovmap.map import InstanceMap
from ovmap.query import TextEncoder, text_encoder_for
from ovmap.utils.readback import resolved
from ovmap.view.page import ViewData

log = logging.getLogger("ovmap.view")


@dataclass(frozen=True)
class MapFile:
    """One map the viewer can show: its scene's name and its file."""

    scene: str
    path: Path


class ViewSource:
    """The maps under ``path`` and how to load each with its scene.

    ``path`` may be:

    - a run folder of ``ovmap`` (``maps/*.npz``, ``config.yaml``),
    - one map file (``.npz``),
    - an ``ovmap-live`` run folder or its ``live/`` folder (``live/latest.npz``, rewritten as
      snapshots land: ``follow`` is then true and the viewer reloads it when it changes).

    Args:
        path: the folder or file.
        encoder: a CLIP text encoder for queries and semantic labels; None = the one the map's
            config names, loaded on first use from the local cache (never downloaded).

    Raises:
        InputError: ``path`` does not exist or holds no map.
    """

    def __init__(self, path: str | Path, encoder: TextEncoder | None = None):
        path = Path(path)
        if not path.exists():
            raise InputError("no run folder or map file here", path=path)
        self.path = path
        self.encoder = encoder
        self._encoder_error = ""
        self._scenes: dict[str, tuple] = {}  # scene name → (scene or None, note)
        if path.is_file():
            if path.suffix != ".npz":
                raise InputError("ovmap-view shows .npz instance maps or run folders", path=path)
            self.root, self.follow = path.parent, path.name == LATEST
            self._files = [path]
        else:
            if path.name == "live" or (path / LATEST).exists():
                live_dir = path
            else:
                live_dir = path / "live" if (path / "live").is_dir() else None
            maps = sorted((path / "maps").glob("*.npz")) if (path / "maps").is_dir() else []
            if not maps:
                maps = sorted(p for p in path.glob("*.npz") if p.name != LATEST)
            if live_dir is not None:
                self.root, self.follow = live_dir.parent, True
                self._files = [live_dir / LATEST]
            elif maps:
                self.root, self.follow, self._files = path, False, maps
            else:
                raise InputError(
                    "no instance map here: expected a run folder (maps/*.npz), a live run "
                    "(live/latest.npz) or a .npz file",
                    path=path,
                )

    @property
    def files(self) -> list[Path]:
        """The map files, one per scene (a live run: its snapshot, which may not exist yet)."""
        return list(self._files)

    def stamp(self, file: Path) -> tuple[int, int] | None:
        """(mtime ns, size) of a map file, None while it does not exist (a live run starting)."""
        try:
            st = file.stat()
        except FileNotFoundError:
            return None
        return st.st_mtime_ns, st.st_size

    def run_config(self) -> dict:
        """The run's resolved config (``config.yaml``, else Hydra's ``.hydra/config.yaml``), or
        {} when the folder has none.

        Raises:
            InputError: the file is not YAML, or is refused as code
                (``ovmap.config.readback.check_readback``), naming it.
        """
        for candidate in (self.root / "config.yaml", self.root / ".hydra" / "config.yaml"):
            if candidate.is_file():
                try:
                    data = yaml.safe_load(candidate.read_text())
                except (yaml.YAMLError, UnicodeDecodeError) as exc:
                    raise InputError(f"not a readable YAML config ({exc})", path=candidate) from exc
                if not isinstance(data, dict):
                    return {}
                return resolved(data, candidate, what="the run's config")
        return {}

    def load(self, file: Path) -> ViewData:
        """The map in ``file`` with its scene's ground truth, frames and semantic labels where
        they can be had; what could not be had is said in ``ViewData.note``."""
        imap = InstanceMap.load(file)  # its config checked as it is read (check_readback)
        config, origin = (imap.config, file) if imap.config else (self.run_config(), self.root)
        notes = []
        scene, why = self._scene(imap.scene_name, config, origin)
        if why:
            notes.append(why)
        gt = frames = None
        if scene is not None:
            frames = scene.frames
            if scene.gt is not None:
                gt = gt_on(imap.points, scene)
                grown = imap.provenance.get("prior") is False  # a live map's own cloud
                if not grown and imap.points.shape != scene.points.shape:
                    notes.append(
                        f"the map's {imap.points.shape[0]} points are not the "
                        f"{scene.points.shape[0]} of the scene its config rebuilds (another "
                        "mesh?): its ground truth is carried to them by nearest neighbour."
                    )
            else:
                notes.append(f"scene {imap.scene_name} has no ground truth")
        labels, names, why = self._labels(imap, config)
        if why:
            notes.append(why)
        base = agnostic_base(config)
        if base not in AGNOSTIC_BASES:
            notes.append(
                f"the map's config names an unknown benchmark {base!r}: scannet200's used."
            )
            base = "scannet200"
        return ViewData.of(imap, gt, labels, names, frames, " ".join(notes), base)

    def _scene(self, name: str, config: dict, origin: Path):
        """The map's scene, rebuilt from the dataset node of its config (read from ``origin``)
        through its registered schema and allow-list (``ovmap.config.readback.rebuild``), or
        None with why not."""
        if name in self._scenes:
            return self._scenes[name]
        node = config.get("dataset") if isinstance(config, dict) else None
        if not isinstance(node, dict) or "_target_" not in node:
            out = (None, "the map's config names no dataset: no ground truth, crops or frusta.")
        else:
            try:
                dataset = rebuild(config, "dataset", origin, what="the map's config")
                out = (dataset.load_scene(name), "")
            except (OvmapError, OSError, ValueError, KeyError, TypeError) as exc:
                log.warning("cannot load scene %s for the viewer: %s", name, exc)
                out = (None, f"cannot load scene {name} ({exc}): no ground truth, crops or frusta.")
        self._scenes[name] = out
        return out

    def text_encoder(self, config: dict) -> tuple[TextEncoder | None, str]:
        """The text encoder for queries (given, or the map's CLIP model from the local cache),
        or None with why not."""
        if self.encoder is None and not self._encoder_error:
            try:
                self.encoder = text_encoder_for(config)
            except (OvmapError, ImportError, OSError, RuntimeError) as exc:
                self._encoder_error = f"the CLIP text encoder is not available here ({exc})"
        return self.encoder, self._encoder_error

    def _labels(self, imap: InstanceMap, config: dict):
        if imap.features is None:
            return (
                None,
                None,
                "the map has no CLIP features (made without embed=clip): no "
                "text queries or semantic labels.",
            )
        encoder, why = self.text_encoder(config)
        if encoder is None:
            return None, None, why + ": no text queries or semantic labels."
        from eval.benchmarks import get_benchmark
        from eval.errors import EvalInputError
        from ovmap.semantic import semantic_labels

        bench = (config.get("eval") or {}).get("benchmark", "scannet200")
        try:
            bench = get_benchmark("scannet200" if bench == "class_agnostic" else bench)
        except EvalInputError as exc:
            return None, None, f"no semantic labels: the map's config names {exc}."
        label_ids, _ = semantic_labels(imap, bench, encoder)
        return label_ids, dict(zip(bench.class_ids, bench.class_names)), ""
