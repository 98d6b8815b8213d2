"""ScanNet v2 scenes (``dataset=scannet``): mesh, segs, aggregation GT and SensReader frames.

Layout read (and written by ``ovmap.testing.write_scannet_scene``), per scene ``<root>/scans/<scene>/``::

    <scene>_vh_clean_2.ply                  mesh: float x y z, uchar rgb(a), triangle faces
    <scene>_vh_clean_2.0.010000.segs.json   segIndices per vertex (→ scene.superpoints)
    <scene>.aggregation.json                segGroups: objectId, label (raw category), segments
    <scene>.txt                             "key = value" meta (colorWidth, fx_depth, ...), optional
    color/<i>.jpg  depth/<i>.png (uint16, depth_scale units per metre, 0 = invalid)
    pose/<i>.txt (4×4 camera-to-world)      intrinsic/intrinsic_{color,depth}.txt (4×4 or 3×3)

plus ``<root>/scannetv2-labels.combined.tsv`` (raw category → ScanNet200 id) and the split
files ``<root>/scannetv2_{train,val,test}.txt``. Test-split scenes may live in
``<root>/scans_test/``. Colour (1296×968) and depth (640×480) keep their own sizes:
``Frame.K`` is the depth intrinsics and ``Frame.rgb_K`` the colour intrinsics.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from eval.classes import scannet200_classes
from ovmap.data.base import Dataset
from ovmap.data.checks import (
    check_image_size,
    check_intrinsics,
    check_pose,
)
from ovmap.data.image_folder import ImageFolderFrameSource, same_camera
from ovmap.data.imageio import image_size
from ovmap.data.labels import LABEL_MAP_NAME, read_label_map
from ovmap.data.plyio import read_ply
from ovmap.data.segs import read_segs_json
from ovmap.data.types import GroundTruth, Scene
from ovmap.errors import InputError
from ovmap.utils.io import read_text
from ovmap.utils.params import AtLeastOne, DepthScale, checked, choices

logger = logging.getLogger(__name__)

Split = Literal["train", "val", "test"]
SPLITS = choices(Split)
_SCAN_DIRS = ("scans", "scans_test")


def mesh_path(scene_dir: Path) -> Path:
    """The scene's mesh, ``<scene>_vh_clean_2.ply``."""
    return scene_dir / f"{scene_dir.name}_vh_clean_2.ply"


def segs_path(scene_dir: Path) -> Path:
    """The scene's superpoints, ``<scene>_vh_clean_2.0.010000.segs.json``."""
    return scene_dir / f"{scene_dir.name}_vh_clean_2.0.010000.segs.json"


def aggregation_path(scene_dir: Path) -> Path:
    """The scene's GT instances, ``<scene>.aggregation.json``."""
    return scene_dir / f"{scene_dir.name}.aggregation.json"


def read_matrix(path: Path, what: str, sizes: tuple[int, ...] = (16,)) -> np.ndarray:
    """Reads a whitespace-separated matrix file (pose or intrinsics) as float64.

    Args:
        path: the txt file.
        what: what the file holds, for messages (``"pose"``).
        sizes: accepted numbers of values: 16 → (4, 4), 9 → (3, 3).

    Raises:
        InputError: naming the file when it is missing, not numbers, or of the wrong size.
    """
    words = read_text(path, f"{what} file").split()
    try:
        values = np.array([float(w) for w in words], dtype=np.float64)
    except ValueError:
        raise InputError(f"{what} file must hold only numbers", path=path) from None
    if values.size not in sizes:
        shapes = " or ".join(f"{math.isqrt(s)}×{math.isqrt(s)}" for s in sizes)
        raise InputError(f"{what} must be a {shapes} matrix; got {values.size} numbers", path=path)
    side = math.isqrt(values.size)
    return values.reshape(side, side)


def read_scene_info(path: Path) -> dict[str, str]:
    """Reads ScanNet's ``<scene>.txt`` (``key = value`` lines); {} when the file is absent."""
    if not path.exists():
        return {}
    text = read_text(path, "scene info file")
    info = {}
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        if sep:
            info[key.strip()] = value.strip()
    return info


def _intrinsics(scene_dir: Path, which: str, info: dict[str, str]) -> tuple[Tensor, Path]:
    """(3, 3) float32 intrinsics of ``which`` (``color`` / ``depth``) and the file they came
    from: the intrinsic/ file, else ``fx_<which>`` … in ``<scene>.txt``."""
    path = scene_dir / "intrinsic" / f"intrinsic_{which}.txt"
    keys = [f"{k}_{which}" for k in ("fx", "fy", "mx", "my")]
    if not path.exists() and all(k in info for k in keys):
        path = scene_dir / f"{scene_dir.name}.txt"
        try:
            fx, fy, cx, cy = (float(info[k]) for k in keys)
        except ValueError:
            raise InputError(f"non-numeric {which} intrinsics", path=path) from None
        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    else:
        k = read_matrix(path, f"{which} intrinsics", (16, 9))[:3, :3]
    check_intrinsics(k, None, path, f"{which} intrinsics")
    return torch.from_numpy(k.astype(np.float32)), path


def _declared_size(info: dict[str, str], which: str, info_path: Path) -> tuple[int, int] | None:
    """(H, W) that ``<scene>.txt`` declares for ``which`` images, or None when it does not."""
    keys = (f"{which}Height", f"{which}Width")
    if not all(k in info for k in keys):
        return None
    try:
        h, w = (int(float(info[k])) for k in keys)
    except ValueError:
        raise InputError(f"non-numeric {keys[1]} / {keys[0]}", path=info_path) from None
    if h < 1 or w < 1:
        raise InputError(f"{keys[1]} × {keys[0]} must be >= 1; got {w}×{h}", path=info_path)
    return h, w


def _image_geometry(
    scene_dir: Path, first: str, info: dict[str, str], which: str, folder: str, suffix: str
) -> tuple[Tensor, tuple[int, int]]:
    """The intrinsics of ``which`` images and their (H, W), checked against each other and
    against ``<scene>.txt``, from the first frame's image header."""
    K, k_path = _intrinsics(scene_dir, which, info)
    image = scene_dir / folder / f"{first}{suffix}"
    what = "depth image" if which == "depth" else "colour image"
    size = image_size(image, what)
    info_path = scene_dir / f"{scene_dir.name}.txt"
    declared = _declared_size(info, which, info_path)
    if declared is not None:
        check_image_size(
            size, declared, image, what, f"{info_path.name} ({which}Width × {which}Height)"
        )
    check_intrinsics(K, size, k_path, f"{which} intrinsics")
    return K, size


def _frame_key(stem: str) -> tuple:
    return (0, int(stem), "") if stem.isdigit() else (1, 0, stem)


def _stems(folder: Path, suffix: str) -> set[str]:
    if not folder.is_dir():
        raise InputError("frame folder not found (the SensReader export is expected)", path=folder)
    return {p.stem for p in folder.iterdir() if p.suffix.lower() == suffix}


def _frame_ids(scene_dir: Path) -> list[str]:
    """Sorted frame stems present in color/, depth/ and pose/ alike."""
    color = _stems(scene_dir / "color", ".jpg")
    depth = _stems(scene_dir / "depth", ".png")
    pose = _stems(scene_dir / "pose", ".txt")
    for name, other, suffix in (("depth", depth, ".png"), ("pose", pose, ".txt")):
        if other != color:
            lacking = sorted(color - other, key=_frame_key)[:5]
            extra = sorted(other - color, key=_frame_key)[:5]
            detail = f"missing {name}/ for {lacking}" if lacking else f"no colour image for {extra}"
            raise InputError(
                f"color/ has {len(color)} .jpg frames but {name}/ has {len(other)} {suffix} "
                f"files: {detail}",
                path=scene_dir / name,
            )
    if not color:
        raise InputError("no frames (color/*.jpg) in the SensReader export", path=scene_dir)
    return sorted(color, key=_frame_key)


class ScanNetDataset(Dataset):
    """ScanNet v2 scenes from a dataset root (``dataset=scannet``).

    Args:
        root: the dataset root holding ``scans/`` (and ``scannetv2-labels.combined.tsv``,
            ``scannetv2_<split>.txt``).
        scenes: scene ids to load, in run order; takes precedence over ``split`` (the split is
            then ignored, with one info line, so ``dataset.scenes=[...]`` works on top of the
            config's default split).
        split: ``train``, ``val`` or ``test``: the scenes listed in ``<root>/scannetv2_<split>.txt``.
            Neither given: every scene folder under ``<root>/scans/``.
        frame_stride: keep every ``frame_stride``-th of the sorted frame ids (OV-MAP: 10).
        max_frames: keep at most this many frames (the first ones after stride), None = all.
        load_gt: build ``scene.gt`` from the aggregation file when the scene has one.
        depth_scale: depth png units per metre (ScanNet: 1000, millimetres).

    Raises:
        InputError: an unknown split, a missing split file, or a scene id not found under the root (the message lists some that exist).
    """

    name = "scannet"

    @checked("dataset")
    def __init__(
        self,
        root: str,
        scenes: list[str] | None = None,
        split: Split | None = None,
        frame_stride: AtLeastOne = 10,
        max_frames: AtLeastOne | None = None,
        load_gt: bool = True,
        depth_scale: DepthScale = 1000.0,
    ):
        self.root = Path(root)
        self.frame_stride = frame_stride
        self.max_frames = max_frames
        self.depth_scale = float(depth_scale)
        self.load_gt = bool(load_gt)
        if scenes is not None and split is not None:
            logger.info("ScanNet: scenes given, so split %r is ignored", split)
            split = None
        if isinstance(scenes, str):
            scenes = [scenes]
        if scenes is not None:
            self._names = [str(s) for s in scenes]  # Hydra ListConfig → list
        elif split is not None:
            self._names = self._read_split(split)
        else:
            scans = self.root / "scans"
            if not scans.is_dir():
                raise InputError("no scans/ folder under the ScanNet root", path=scans)
            self._names = sorted(p.name for p in scans.iterdir() if p.is_dir())
            if not self._names:
                raise InputError("no scene folders under scans/", path=scans)
        for name in self._names:
            self.scene_dir(name)
        self._label_map: dict[str, int] | None = None

    def _read_split(self, split: str) -> list[str]:
        path = self.root / f"scannetv2_{split}.txt"
        names = read_text(path, "split file", f"split file for {split!r} not found").split()
        if not names:
            raise InputError("split file lists no scenes", path=path)
        return names

    def scene_dir(self, name: str) -> Path:
        """The folder of scene ``name`` (``scans/`` first, then ``scans_test/``)."""
        for sub in _SCAN_DIRS:
            folder = self.root / sub / name
            if folder.is_dir():
                return folder
        scans = self.root / "scans"
        have = sorted(p.name for p in scans.iterdir() if p.is_dir()) if scans.is_dir() else []
        shown = ", ".join(have[:5]) + (", ..." if len(have) > 5 else "") if have else "none"
        raise InputError(
            f"scene {name!r} not found under {'/ or '.join(_SCAN_DIRS)}/ ({len(have)} scenes "
            f"there: {shown})",
            path=self.root,
        )

    def scene_names(self) -> list[str]:
        return list(self._names)

    def label_map(self) -> dict[str, int]:
        """raw category → ScanNet200 id, from ``<root>/scannetv2-labels.combined.tsv`` (cached)."""
        if self._label_map is None:
            self._label_map = read_label_map(self.root / LABEL_MAP_NAME)
        return self._label_map

    def _frames(self, scene_dir: Path, info: dict[str, str]) -> tuple[ImageFolderFrameSource, int]:
        ids = _frame_ids(scene_dir)[:: self.frame_stride]
        poses = np.stack([read_matrix(scene_dir / "pose" / f"{s}.txt", "pose") for s in ids])
        finite = np.isfinite(poses).all(axis=(1, 2))  # (T,)
        skipped = int((~finite).sum())
        if skipped:
            logger.warning(
                "%s: skipped %d of %d frames whose pose has inf/NaN (untracked frames)",
                scene_dir / "pose",
                skipped,
                len(ids),
            )
        keep = np.flatnonzero(finite)[: self.max_frames]
        if keep.size == 0:
            raise InputError("no frame with a finite pose", path=scene_dir / "pose")
        for i in keep:
            check_pose(poses[i], scene_dir / "pose" / f"{ids[i]}.txt")
        first = ids[keep[0]]
        depth_K, depth_size = _image_geometry(scene_dir, first, info, "depth", "depth", ".png")
        color_K, color_size = _image_geometry(scene_dir, first, info, "color", "color", ".jpg")
        stems = [ids[i] for i in keep]
        source = ImageFolderFrameSource(
            stems,
            [scene_dir / "color" / f"{s}.jpg" for s in stems],
            [scene_dir / "depth" / f"{s}.png" for s in stems],
            torch.from_numpy(poses[keep].astype(np.float32)),
            depth_K,
            None if same_camera(depth_K, color_K, depth_size, color_size) else color_K,
            depth_size,
            color_size,
            self.depth_scale,
        )
        return source, skipped

    def _ground_truth(self, scene_dir: Path, segs: Tensor) -> GroundTruth:
        path = aggregation_path(scene_dir)
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"cannot read the aggregation file ({exc})", path=path) from None
        groups = data.get("segGroups") if isinstance(data, dict) else None
        if not isinstance(groups, list):
            raise InputError("aggregation file has no 'segGroups' list", path=path)
        labels = self.label_map()
        valid = {c.id for c in scannet200_classes()}
        seg = segs.numpy()
        values, inverse = np.unique(seg, return_inverse=True)  # (S,), (N,)
        seg_gt = np.zeros(values.shape[0], dtype=np.int64)  # (S,)
        for g in groups:
            try:
                instance = int(g["objectId"]) + 1
                label, segments = str(g["label"]), [int(s) for s in g["segments"]]
            except (KeyError, TypeError, ValueError):
                raise InputError(
                    "each segGroup needs objectId, label and a segments list of ints", path=path
                ) from None
            if not 1 <= instance < 1000:
                raise InputError(f"objectId {instance - 1} outside 0..998", path=path)
            label_id = labels.get(label, 0)
            if label_id not in valid:
                continue  # not a ScanNet200 class: stays unannotated
            pos = np.searchsorted(values, segments)
            pos = pos[
                (pos < values.shape[0]) & (values[np.minimum(pos, values.shape[0] - 1)] == segments)
            ]
            seg_gt[pos] = label_id * 1000 + instance
        return GroundTruth(torch.from_numpy(seg_gt[inverse]))

    def load_scene(self, name: str) -> Scene:
        """Loads scene ``name``: mesh, superpoints, GT (if ``load_gt``) and lazy frames."""
        scene_dir = self.scene_dir(name)
        mesh = read_ply(mesh_path(scene_dir))
        if mesh.colors is None:
            raise InputError("mesh has no red/green/blue vertex colours", path=mesh_path(scene_dir))
        notes = []
        if mesh.faces is None:
            notes.append("mesh has no faces (a bare cloud): mesh superpoints need faces")
            logger.warning("%s: %s", mesh_path(scene_dir), notes[-1])
        n = mesh.points.shape[0]
        segs_file = segs_path(scene_dir)
        superpoints = read_segs_json(segs_file, num_points=n) if segs_file.exists() else None
        gt = None
        if self.load_gt and aggregation_path(scene_dir).exists():
            if superpoints is None:
                raise InputError(
                    "the segs.json file is needed to read the aggregation GT", path=segs_file
                )
            gt = self._ground_truth(scene_dir, superpoints)
        info = read_scene_info(scene_dir / f"{name}.txt")
        frames, skipped = self._frames(scene_dir, info)
        meta = {
            "mesh": str(mesh_path(scene_dir)),
            "dataset": "scannet",
            "root": str(scene_dir),
            "info": info,
            "frame_stride": self.frame_stride,
            "skipped_frames": skipped,
            "notes": notes,
        }
        return Scene(
            name=name,
            points=mesh.points,
            colors=mesh.colors,
            faces=mesh.faces,
            frames=frames,
            gt=gt,
            superpoints=superpoints,
            meta=meta,
        )
