"""Lazy ray-cast rendering of synthetic frames (RGB, z-depth, instance image) with open3d Embree."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, FrameSource, check_tensor
from ovmap.synthetic.artefacts import SensorArtefacts, apply_sensor_artefacts, frame_generator
from ovmap.synthetic.mesh import SyntheticMesh

if TYPE_CHECKING:
    import open3d as o3d

LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])
"""Direction towards the fixed light (world frame)."""
AMBIENT, DIFFUSE = 0.45, 0.55
SKY = (200, 200, 205)
"""Colour where a ray hits nothing (above the walls: there is no ceiling)."""
_MISS = np.iinfo(np.uint32).max  # open3d's primitive id of a ray that hit nothing


class RenderLayers(NamedTuple):
    """What one ray cast gives, before sensor artefacts.

    Attributes:
        depth: (H, W) float32 clean z-depth in metres, 0 = nothing hit.
        rgb: (H, W, 3) uint8 shaded colour with mild noise.
        instance_ids: (H, W) int64 GT id of the hit face, 0 = nothing hit.
        reflective: (H, W) bool, the hit face is glass, mirror or screen.
        cos_incidence: (H, W) float32 |cos| between the ray and the hit face's normal (0 = miss).
    """

    depth: Tensor
    rgb: Tensor
    instance_ids: Tensor
    reflective: Tensor
    cos_incidence: Tensor


def camera_rays(K: Tensor, height: int, width: int) -> Tensor:
    """(H, W, 3) float64 camera-frame ray directions with unit z: ``K^-1 [u, v, 1]``.

    Pixel centres are at integer (u, v); a hit at ray parameter t has z-depth ``t · dir_z = t``.

    Example:
        >>> K = torch.tensor([[10.0, 0, 1.0], [0, 10.0, 1.0], [0, 0, 1]])
        >>> camera_rays(K, 3, 3)[0, 2].tolist()
        [0.1, -0.1, 1.0]
    """
    K = K.to(torch.float64)
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64),
        torch.arange(width, dtype=torch.float64),
        indexing="ij",
    )
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


class SyntheticFrameSource(FrameSource):
    """Frames of a synthetic scene, ray-cast on demand from its mesh (nothing is held).

    ``load(i)`` renders frame ``i`` with the sensor artefacts; ``render(i, artefacts=False)``
    gives the clean depth. The Embree scene is built on the first render and cached; it is not
    pickled (``__getstate__`` drops it), so a source can travel to another process.

    Args:
        mesh: the scene mesh with per-face GT ids and reflectivity.
        poses: (T, 4, 4) camera-to-world, OpenCV axes.
        K: (3, 3) intrinsics of every frame (depth and colour share them).
        image_size: (H, W) pixels.
        artefacts: the depth-sensor artefacts of ``load``.
        seed: scene seed; frame i's noise is seeded by (seed, i).
    """

    def __init__(
        self,
        mesh: SyntheticMesh,
        poses: Tensor,
        K: Tensor,
        image_size: tuple[int, int],
        artefacts: SensorArtefacts,
        seed: int,
    ):
        check_tensor("poses", poses, (None, 4, 4), (torch.float32, torch.float64))
        check_tensor("K", K, (3, 3), (torch.float32, torch.float64))
        self.mesh = mesh
        self._poses = poses.to(torch.float32)
        self._K = K.to(torch.float32)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.artefacts = artefacts
        self.seed = int(seed)
        self._raycaster: o3d.t.geometry.RaycastingScene | None = None
        self._dirs_cam: Tensor | None = None
        self._colors = mesh.colors.to(torch.float32)
        self._light = torch.from_numpy(LIGHT).to(torch.float32)
        self._sky = torch.tensor(SKY, dtype=torch.float32)

    def __len__(self) -> int:
        return int(self._poses.shape[0])

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_raycaster"] = None  # an Embree scene cannot be pickled; rebuilt on demand
        state["_dirs_cam"] = None
        state["_colors"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._colors = self.mesh.colors.to(torch.float32)

    def poses(self) -> Tensor:
        """(T, 4, 4) float32 camera-to-world of every frame, without rendering."""
        return self._poses.clone()

    def intrinsics(self) -> Tensor:
        """(T, 3, 3) float32 intrinsics of every frame, without rendering."""
        return self._K.expand(len(self), 3, 3).clone()

    @property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """The cached Embree scene of the mesh (built on first use)."""
        if self._raycaster is None:
            import open3d as o3d  # heavy: only rendering needs it (maps of saved scenes don't)

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(self.mesh.vertices.numpy()),
                o3d.core.Tensor(self.mesh.faces.numpy().astype(np.uint32)),
            )
            self._raycaster = scene
        return self._raycaster

    def render_layers(self, i: int) -> RenderLayers:
        """Ray-casts frame ``i`` and shades it (no sensor artefacts)."""
        n = len(self)
        if not 0 <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        h, w = self.image_size
        if self._dirs_cam is None:
            self._dirs_cam = camera_rays(self._K, h, w).to(torch.float32)  # (H, W, 3), unit z
        dirs_cam = self._dirs_cam
        pose = self._poses[i]
        dirs = dirs_cam @ pose[:3, :3].T  # (H, W, 3) world
        rays = torch.cat([pose[:3, 3].expand(h, w, 3), dirs], -1).contiguous()
        import open3d as o3d

        hit = self.raycaster.cast_rays(o3d.core.Tensor(rays.numpy()))
        t_hit = torch.from_numpy(hit["t_hit"].numpy())  # (H, W) in units of |dir|
        prim = torch.from_numpy(hit["primitive_ids"].numpy().astype(np.int64))
        valid = prim != _MISS
        face = torch.where(valid, prim, 0)
        # t is measured along the unnormalised ray whose camera z is 1, so z-depth = t · dir_z
        depth = torch.where(valid, t_hit * dirs_cam[..., 2], 0.0)
        normal = torch.from_numpy(hit["primitive_normals"].numpy())  # (H, W, 3) unit face normals
        unit = dirs / dirs.norm(dim=-1, keepdim=True)
        cos = (unit * normal).sum(-1)  # (H, W) < 0 when the face points at the camera
        normal = torch.where((cos > 0)[..., None], -normal, normal)  # two-sided shading
        cos_incidence = torch.where(valid, cos.abs(), 0.0)
        ids = torch.where(valid, self.mesh.face_ids[face], 0)
        reflective = valid & self.mesh.face_reflective[face]

        uv = torch.from_numpy(hit["primitive_uvs"].numpy())  # (H, W, 2) barycentric of corners 1, 2
        bary = torch.cat([1 - uv.sum(-1, keepdim=True), uv], -1)  # (H, W, 3)
        corner_colors = self._colors[self.mesh.faces[face]]  # (H, W, 3 corners, 3 channels)
        albedo = torch.einsum("hwk,hwkc->hwc", bary, corner_colors)  # (H, W, 3)
        lambert = AMBIENT + DIFFUSE * (normal @ self._light).clamp(min=0)  # (H, W)
        color = albedo * lambert[..., None]
        if bool(reflective.any()):
            # glass, mirrors, screens: dark, with a sky-to-floor reflection and a Fresnel rim
            up = unit[..., 2] - 2 * (unit * normal).sum(-1) * normal[..., 2]  # reflected ray's z
            env = 40 + 110 * (0.5 + 0.5 * up)
            fresnel = (1 - cos_incidence).pow(5)
            glass = 0.35 * albedo + ((0.3 + 0.7 * fresnel) * env)[..., None]
            color = torch.where(reflective[..., None], glass, color)
        color = torch.where(valid[..., None], color, self._sky)
        noise = torch.randn(h, w, 3, generator=frame_generator(self.seed, i, 100))
        rgb = (color + 3.0 * noise).round_().clamp_(0, 255).to(torch.uint8)
        return RenderLayers(depth, rgb, ids, reflective, cos_incidence)

    def render(self, i: int, artefacts: bool = True) -> Frame:
        """Renders frame ``i``; ``artefacts=False`` gives the clean z-depth.

        Returns:
            A ``Frame`` with rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid),
            K (3, 3), cam_to_world (4, 4), instance_ids (H, W) int64 and name ``"%06d" % i``.
        """
        layers = self.render_layers(i)
        depth = layers.depth
        if artefacts and self.artefacts.any_enabled:
            depth = apply_sensor_artefacts(
                depth,
                layers.reflective,
                layers.cos_incidence,
                layers.instance_ids,
                self.artefacts,
                self.seed,
                i,
            )
        return Frame(
            rgb=layers.rgb,
            depth=depth,
            K=self._K.clone(),
            cam_to_world=self._poses[i].clone(),
            index=i,
            instance_ids=layers.instance_ids,
        )

    def load(self, i: int) -> Frame:
        return self.render(i, artefacts=True)
