"""`FolderDataset` (``dataset=folder``): your own posed RGB-D frames in a simple folder layout.

See ``docs/own-rgbd.md``. Layout::

    <root>/<scene>/color/<stem>.jpg|png   colour (any size)
    <root>/<scene>/depth/<stem>.png       16-bit depth, metres = value / depth_scale
    <root>/<scene>/poses/<stem>.txt       4×4 camera-to-world, OpenCV camera axes
    <root>/<scene>/intrinsics.txt|json    3×3 K of the depth image (json may add "color")
    <root>/<scene>/mesh.ply | cloud.ply   optional; otherwise a TSDF mesh is fused and cached

When no mesh is given, one is fused from the frames (``ovmap.ops.tsdf.fuse_tsdf``) and cached as
``<scene>/mesh_tsdf.ply`` with its parameters in ``mesh_tsdf.json`` (``ovmap.data.tsdf_cache``);
it is rebuilt when a frame file is newer or the parameters / frames differ.
``ovmap.testing.write_folder_scene`` writes a scene in this layout.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ovmap.data.base import Dataset
from ovmap.data.checks import (
    check_image_size,
    check_intrinsics,
)
from ovmap.data.image_folder import ImageFolderFrameSource, same_camera
from ovmap.data.imageio import (
    MeshData,
    image_size,
    intrinsics_matrix,
    natural_key,
    read_mesh,
    read_pose_txt,
    scale_intrinsics,
)
from ovmap.data.tsdf_cache import TSDF_MESH as TSDF_MESH  # the cache's name, for callers
from ovmap.data.tsdf_cache import cached_tsdf_mesh
from ovmap.data.types import Scene, SceneStream
from ovmap.errors import InputError
from ovmap.utils.params import AtLeastOne, DepthScale, Metres, checked

log = logging.getLogger(__name__)

_COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")


def _k_from_json(obj: object, path: Path, where: str) -> Tensor:
    if isinstance(obj, dict) and "K" in obj:
        K = np.asarray(obj["K"], dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"{where}K must be 3×3; got shape {K.shape}", path=path)
        return torch.from_numpy(K.astype(np.float32))
    if isinstance(obj, dict) and all(k in obj for k in ("fx", "fy", "cx", "cy")):
        return intrinsics_matrix(
            float(obj["fx"]), float(obj["fy"]), float(obj["cx"]), float(obj["cy"])
        )
    raise InputError(
        f'{where}intrinsics must be {{"fx", "fy", "cx", "cy"}} or {{"K": [[...], [...], [...]]}}',
        path=path,
    )


def read_intrinsics(folder: str | Path) -> tuple[Tensor, Tensor | None, Path]:
    """Reads ``intrinsics.txt`` (3×3, or a 4×4 whose top-left is K) or ``intrinsics.json``.

    Returns:
        (depth K (3, 3) float32, colour K (3, 3) float32 or None, the file read).
    """
    folder = Path(folder)
    txt, js = folder / "intrinsics.txt", folder / "intrinsics.json"
    if js.is_file():
        try:
            obj = json.loads(js.read_text())
        except json.JSONDecodeError as error:
            raise InputError(f"not valid JSON: {error}", path=js) from None
        K = _k_from_json(obj, js, "")
        color = obj.get("color") if isinstance(obj, dict) else None
        rgb_K = None if color is None else _k_from_json(color, js, '"color": ')
        return K, rgb_K, js
    if txt.is_file():
        try:
            values = np.array(txt.read_text().split(), dtype=np.float64)
        except ValueError:
            raise InputError("intrinsics file holds a non-number", path=txt) from None
        if values.size == 9:
            K = values.reshape(3, 3)
        elif values.size == 16:
            K = values.reshape(4, 4)[:3, :3]
        else:
            raise InputError(f"intrinsics must be 3×3 (9 numbers); got {values.size}", path=txt)
        return torch.from_numpy(K.astype(np.float32)), None, txt
    raise InputError("no intrinsics.txt or intrinsics.json", path=folder)


def _declared_size(path: Path) -> tuple[int, int] | None:
    """(H, W) an ``intrinsics.json`` declares with optional ``"width"`` / ``"height"``."""
    if path.suffix != ".json":
        return None
    obj = json.loads(path.read_text())
    if not isinstance(obj, dict) or ("width" not in obj and "height" not in obj):
        return None
    try:
        h, w = int(obj["height"]), int(obj["width"])
    except (KeyError, TypeError, ValueError):
        raise InputError(
            '"width" and "height" go together, as integers (the depth image size)', path=path
        ) from None
    return h, w


def _stems(folder: Path, suffixes: tuple[str, ...], what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise InputError(f"{what} folder does not exist", path=folder)
    found: dict[str, Path] = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith("."):
            if p.stem in found:
                raise InputError(
                    f"two {what} files share the stem {p.stem!r}: {found[p.stem].name}, {p.name}",
                    path=p,
                )
            found[p.stem] = p
    return found


class FolderDataset(Dataset):
    """Posed RGB-D frames from your own sensor in the layout of ``docs/own-rgbd.md``.

    Args:
        root: a folder of scene folders, or one scene folder itself (it has ``color/``).
        scenes: scene folder names under ``root``; None = every sub-folder with ``color/``
            (or ``root`` itself, named after the folder).
        depth_scale: depth PNG value per metre (1000 = millimetres).
        frame_stride: keep every n-th frame (stems in natural order).
        max_frames: keep at most this many frames after the stride; None = all.
        tsdf_voxel, tsdf_trunc, max_depth: TSDF fusion voxel size, truncation and depth cut-off
            (metres), used only when the scene has no ``mesh.ply`` / ``cloud.ply``.

    When colour and depth differ in size and ``intrinsics.json`` has no ``"color"`` entry, the
    colour K is the depth K scaled by the size ratio (``scale_intrinsics``).
    """

    name = "folder"

    @checked("dataset")
    def __init__(
        self,
        root: str,
        scenes: list[str] | None = None,
        depth_scale: DepthScale = 1000.0,
        frame_stride: AtLeastOne = 1,
        max_frames: AtLeastOne | None = None,
        tsdf_voxel: Metres = 0.02,
        tsdf_trunc: Metres = 0.08,
        max_depth: Metres = 4.0,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("folder dataset root does not exist", path=self.root)
        self.depth_scale = float(depth_scale)
        self.frame_stride = int(frame_stride)
        self.max_frames = None if max_frames is None else int(max_frames)
        self.tsdf = {
            "voxel": float(tsdf_voxel),
            "trunc": float(tsdf_trunc),
            "max_depth": float(max_depth),
        }
        self._folders: dict[str, Path] = {}
        if (self.root / "color").is_dir():
            self._folders[self.root.resolve().name] = self.root
        else:
            for p in sorted(self.root.iterdir(), key=lambda p: natural_key(p.name)):
                if (p / "color").is_dir():
                    self._folders[p.name] = p
        if scenes is not None:
            wanted = [str(s) for s in scenes]
            for s in wanted:
                if s not in self._folders:
                    raise InputError(f"scene {s!r} has no color/ folder", path=self.root / s)
            self._folders = {s: self._folders[s] for s in wanted}
        if not self._folders:
            raise InputError(
                "no scene found (a scene folder holds color/, depth/, poses/)", path=self.root
            )

    def scene_names(self) -> list[str]:
        return list(self._folders)

    def frame_source(self, name: str) -> ImageFolderFrameSource:
        """The scene's frames (stride and ``max_frames`` applied); reads poses and headers only."""
        folder = self._folder(name)
        colors = _stems(folder / "color", _COLOR_SUFFIXES, "colour")
        depths = _stems(folder / "depth", (".png",), "depth")
        poses = _stems(folder / "poses", (".txt",), "pose")
        if not colors:
            raise InputError("no colour images (.jpg/.png)", path=folder / "color")
        for stem in sorted(set(colors) | set(depths) | set(poses), key=natural_key):
            for found, sub, ext in (
                (colors, "color", ".jpg|.png"),
                (depths, "depth", ".png"),
                (poses, "poses", ".txt"),
            ):
                if stem not in found:
                    raise InputError(
                        f"frame {stem!r} has no {sub} file (every stem needs color/, depth/ "
                        "and poses/ files)",
                        path=folder / sub / f"{stem}{ext}",
                    )
        stems = sorted(colors, key=natural_key)[:: self.frame_stride][: self.max_frames]
        K, rgb_K, k_path = read_intrinsics(folder)
        depth_size = image_size(depths[stems[0]], "depth image")
        color_size = image_size(colors[stems[0]], "colour image")
        declared = _declared_size(k_path)
        if declared is not None:
            check_image_size(
                depth_size,
                declared,
                depths[stems[0]],
                "depth image",
                f"{k_path.name} (width × height)",
            )
        check_intrinsics(K, depth_size, k_path, "depth intrinsics")
        if color_size != depth_size and rgb_K is None:
            rgb_K = scale_intrinsics(K, depth_size, color_size)
        elif rgb_K is not None and same_camera(K, rgb_K, depth_size, color_size):
            rgb_K = None
        if rgb_K is not None:
            check_intrinsics(rgb_K, color_size, k_path, "colour intrinsics")
        pose_t = torch.stack([read_pose_txt(poses[s]) for s in stems])
        return ImageFolderFrameSource(
            stems,
            [colors[s] for s in stems],
            [depths[s] for s in stems],
            pose_t,
            K,
            rgb_K,
            depth_size,
            color_size,
            self.depth_scale,
        )

    def _folder(self, name: str) -> Path:
        if name not in self._folders:
            raise InputError(
                f"unknown scene {name!r}; this dataset has {', '.join(self._folders)}",
                path=self.root,
            )
        return self._folders[name]

    def _tsdf_mesh(
        self, folder: Path, frames: ImageFolderFrameSource
    ) -> tuple[MeshData, Path, str]:
        inputs = [*frames.colors, *frames.depths]
        inputs += [folder / "poses" / f"{s}.txt" for s in frames.stems]
        inputs += [
            p for p in (folder / "intrinsics.txt", folder / "intrinsics.json") if p.is_file()
        ]
        return cached_tsdf_mesh(
            frames,
            folder,
            self.tsdf["voxel"],
            self.tsdf["trunc"],
            self.tsdf["max_depth"],
            key={"depth_scale": self.depth_scale, "frames": frames.stems},
            inputs=inputs,
            label=f"folder {folder.name}",
            reason="no mesh.ply / cloud.ply",
            log=log,
        )

    def stream(self, name: str) -> Scene | SceneStream:
        """The folder's frames alone (no TSDF mesh fused) when it has no mesh or cloud, else
        the scene."""
        folder = self._folder(name)
        if (folder / "mesh.ply").is_file() or (folder / "cloud.ply").is_file():
            return self.load_scene(name)
        return SceneStream(name, self.frame_source(name), {"root": str(folder), "live": "no mesh"})

    def load_scene(self, name: str) -> Scene:
        folder = self._folder(name)
        frames = self.frame_source(name)
        for candidate, kind in ((folder / "mesh.ply", "mesh"), (folder / "cloud.ply", "cloud")):
            if candidate.is_file():
                mesh, mesh_path, source = read_mesh(candidate), candidate, kind
                break
        else:
            mesh, mesh_path, source = self._tsdf_mesh(folder, frames)
        return Scene(
            name=name,
            points=mesh.points,
            colors=mesh.colors,
            faces=mesh.faces,
            frames=frames,
            meta={
                "root": str(folder),
                "mesh": str(mesh_path),
                "mesh_source": source,
                "frame_stride": self.frame_stride,
            },
        )
