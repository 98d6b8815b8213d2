"""`ReplicaDataset` (``dataset=replica``): Replica scans in the NICE-SLAM layout.

Layout (NICE-SLAM's ``Replica.zip``)::

    <root>/<scene>/results/frame%06d.jpg   colour, width × height
    <root>/<scene>/results/depth%06d.png   uint16, metres = value / depth_scale
    <root>/<scene>/traj.txt                one 4×4 camera-to-world per line (16 numbers)
    <root>/<scene>_mesh.ply                (or <root>/<scene>/<scene>_mesh.ply)
    <gt_dir or root/ground_truth>/<scene>.txt   optional GT, one label_id*1000+instance per vertex

``ovmap.testing.write_replica_scene`` writes a scene in this layout.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from ovmap.data.base import Dataset
from ovmap.data.checks import check_intrinsics
from ovmap.data.image_folder import ImageFolderFrameSource, check_configured_size
from ovmap.data.imageio import (
    image_size,
    intrinsics_matrix,
    read_gt_txt,
    read_mesh,
    read_traj_txt,
)
from ovmap.data.types import GroundTruth, Scene
from ovmap.errors import InputError
from ovmap.utils.params import AtLeastOne, DepthScale, checked

log = logging.getLogger(__name__)

_COLOR = re.compile(r"frame(\d+)\.(jpg|jpeg|png)", re.IGNORECASE)
_DEPTH = re.compile(r"depth(\d+)\.png", re.IGNORECASE)


class ReplicaDataset(Dataset):
    """Replica in the NICE-SLAM layout (``dataset=replica``).

    Args:
        root: folder holding ``<scene>/`` and ``<scene>_mesh.ply``.
        scenes: scene names; None = those of the 8 protocol scenes (office0-4, room0-2) found
            under ``root`` (an error when there are none).
        frame_stride: keep every n-th frame (OV-MAP: 10).
        max_frames: keep at most this many frames after the stride; None = all.
        width, height: image size every frame must have.
        fx, fy, cx, cy: intrinsics shared by colour and depth (pixel centres at integers).
        depth_scale: depth PNG value per metre.
        gt_dir: folder of ``<scene>.txt`` GT files; None = ``<root>/ground_truth`` when present.
            With an explicit ``gt_dir`` a missing file is an error; otherwise the scene has no GT.

    Frame names are the colour file stems (``frame000120``); ``Frame.index`` counts kept frames.
    """

    name = "replica"

    @checked("dataset")
    def __init__(
        self,
        root: str,
        scenes: list[str] | None = None,
        frame_stride: AtLeastOne = 10,
        max_frames: AtLeastOne | None = None,
        width: AtLeastOne = 1200,
        height: AtLeastOne = 680,
        fx: float = 600.0,
        fy: float = 600.0,
        cx: float = 599.5,
        cy: float = 339.5,
        depth_scale: DepthScale = 6553.5,
        gt_dir: str | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("Replica root folder does not exist", path=self.root)
        self.frame_stride = int(frame_stride)
        self.max_frames = None if max_frames is None else int(max_frames)
        self.size = (int(height), int(width))
        self.K = intrinsics_matrix(fx, fy, cx, cy)
        self.depth_scale = float(depth_scale)
        self.gt_dir = Path(gt_dir) if gt_dir is not None else None
        if scenes is None:
            from eval.classes import replica_scenes

            self.scenes = [s for s in replica_scenes() if (self.root / s).is_dir()]
            if not self.scenes:
                raise InputError(
                    f"no Replica protocol scene ({', '.join(replica_scenes())}) found",
                    path=self.root,
                )
        else:
            self.scenes = [str(s) for s in scenes]
            for s in self.scenes:
                if not (self.root / s).is_dir():
                    raise InputError(
                        f"Replica scene folder {s!r} does not exist", path=self.root / s
                    )

    def scene_names(self) -> list[str]:
        return list(self.scenes)

    def _mesh_path(self, name: str) -> Path:
        for path in (self.root / f"{name}_mesh.ply", self.root / name / f"{name}_mesh.ply"):
            if path.is_file():
                return path
        raise InputError(
            f"Replica mesh not found (also looked for {self.root / name / f'{name}_mesh.ply'})",
            path=self.root / f"{name}_mesh.ply",
        )

    def _gt_path(self, name: str) -> Path | None:
        if self.gt_dir is not None:
            return self.gt_dir / f"{name}.txt"
        path = self.root / "ground_truth" / f"{name}.txt"
        return path if path.is_file() else None

    def frame_source(self, name: str) -> ImageFolderFrameSource:
        """The scene's frames (stride and ``max_frames`` applied), checked without decoding."""
        folder = self.root / name
        results = folder / "results"
        if not results.is_dir():
            raise InputError("Replica results folder does not exist", path=results)
        colors: dict[int, Path] = {}
        depths: dict[int, Path] = {}
        for p in results.iterdir():
            if m := _COLOR.fullmatch(p.name):
                colors[int(m.group(1))] = p
            elif m := _DEPTH.fullmatch(p.name):
                depths[int(m.group(1))] = p
        if not colors:
            raise InputError("no colour images frame*.jpg", path=results)
        missing = sorted(set(colors) - set(depths))
        if missing:
            raise InputError(
                f"no depth image for colour image {colors[missing[0]].name}",
                path=results / f"depth{missing[0]:06d}.png",
            )
        extra = sorted(set(depths) - set(colors))
        if extra:
            raise InputError(
                f"no colour image for depth image {depths[extra[0]].name}",
                path=results / f"frame{extra[0]:06d}.jpg",
            )
        numbers = sorted(colors)
        traj_path = folder / "traj.txt"
        poses = read_traj_txt(traj_path)
        if poses.shape[0] != len(numbers):
            raise InputError(
                f"trajectory has {poses.shape[0]} poses but there are {len(numbers)} frames",
                path=traj_path,
            )
        keep = list(range(0, len(numbers), self.frame_stride))[: self.max_frames]
        color_paths = [colors[numbers[k]] for k in keep]
        depth_paths = [depths[numbers[k]] for k in keep]
        # check the first pair from the headers, so a misconfigured size fails before any work
        check_configured_size(image_size(color_paths[0]), self.size, color_paths[0], "colour")
        check_configured_size(image_size(depth_paths[0]), self.size, depth_paths[0], "depth")
        what = "intrinsics dataset.fx/fy/cx/cy (against dataset.width/height)"
        check_intrinsics(self.K, self.size, None, what)
        return ImageFolderFrameSource(
            [p.stem for p in color_paths],
            color_paths,
            depth_paths,
            poses[keep],
            self.K,
            None,  # colour and depth share the size and the intrinsics
            self.size,
            self.size,
            self.depth_scale,
            sizes_from="config",
        )

    def load_scene(self, name: str) -> Scene:
        if name not in self.scenes:
            raise InputError(
                f"unknown Replica scene {name!r}; this dataset has {', '.join(self.scenes)}",
                path=self.root,
            )
        frames = self.frame_source(name)
        mesh_path = self._mesh_path(name)
        mesh = read_mesh(mesh_path)
        gt_path = self._gt_path(name)
        gt = None
        if gt_path is not None:
            gt = GroundTruth(read_gt_txt(gt_path, mesh.points.shape[0]))
        log.info(
            "replica %s: %d frames (stride %d), %d vertices from %s, GT %s",
            name,
            len(frames),
            self.frame_stride,
            mesh.points.shape[0],
            mesh_path,
            gt_path or "none",
        )
        return Scene(
            name=name,
            points=mesh.points,
            colors=mesh.colors,
            faces=mesh.faces,
            frames=frames,
            gt=gt,
            meta={
                "root": str(self.root / name),
                "mesh": str(mesh_path),
                "gt": None if gt_path is None else str(gt_path),
                "frame_stride": self.frame_stride,
            },
        )
