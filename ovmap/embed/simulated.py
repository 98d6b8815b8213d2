"""A simulated open-vocabulary encoder: CLIP's interface, answers made from the ground truth.

For measuring the semantic wiring and the view policies where no CLIP weights exist (tests, the
synthetic and ScanNet-format benchmarks): ``embed=simulated``. Never a default, and never for real
data: the features it gives are *made from the scene's ground truth*, so the semantic AP it
yields measures how well the map's instances and crops line up with the ground truth, not how
well CLIP recognises objects.

**Text.** Each text is reduced to a class name: the longest name of the vocabulary (ScanNet200's
200 names) whose words appear, in order and contiguous, in the lower-cased text
(``"a coffee table in a scene"`` → ``coffee table``); a text naming none is kept whole. A name's
*head* is its last word, a trailing plural ``s`` dropped (``books`` → ``book``), shortened to the
longest other vocabulary head of 4 or more letters it ends with (``armchair`` → ``chair``,
``bookshelf`` → ``shelf``). Its feature is::

    t(name) = sqrt(ρ) · u("head:" + head) + sqrt(1 − ρ) · u("name:" + name)

with ``u(s)`` a unit Gaussian vector seeded by ``sha256(seed, s)``. Two names with one head
(chair / office chair / armchair, table / coffee table / end table, book / books) have cosine
similarity ``ρ = related`` (0.5); other pairs about 0 (± 1/sqrt(dim)).

**Images.** The embed stage cuts its crops from frames whose colour is the *ground-truth code
image* (``GroundTruthFrames``): each pixel's 24-bit RGB holds the ground-truth instance id under
it (``label_id * 1000 + instance``, 0 = nothing annotated; black outside a masked crop's mask is
0 too, MaskClustering's white padding is ``PAD_CODE`` and is not part of the crop). A crop's
feature, built in ``preprocess`` from the crop alone, is::

    f = Σ_j w_j · t(class_j)  +  σ · Σ_c g_c · t(c)

over the ground-truth instances j in the crop, ``w_j`` each one's share of the crop's pixels
(padding left out; unannotated and masked-out pixels count in the whole but add no class), and
Gaussian ``g_c ~ N(0, 1)`` over the vocabulary's classes c, so that each class's similarity is
perturbed by about ``σ``. The noise grows as the crop's dominant object gets small in the image
or shares the crop with others (CLIP's failures on tiny and cluttered crops)::

    σ = noise · (1 + small · log2⁺(small_pixels / A) + clutter · (1 − s))

with ``A`` the dominant instance's pixels in the crop and ``s`` its share of the crop's annotated
pixels. ``g`` is drawn from a generator seeded by ``sha256(seed, crop bytes)``: a crop's feature
depends on nothing but its pixels and the seed (not on batching, threads or order). With
``noise=0`` a crop showing one object gives exactly its class's text feature.

``preprocess`` returns the feature laid out in a (3, S, S) tensor (S the smallest side holding
``dim`` values) and ``encode_images`` reads it back, so the embed stage, its batching and its
preprocessing threads run unchanged.

**How the ground truth reaches it.** Only the embed stage sees it, after the map is made:
``EmbedStage`` asks its encoder for the scene to cut crops from (``ClipEncoder.crop_source``;
CLIP's is the scene itself), and this encoder's is the scene with each frame's colour replaced by
the code image (the 2D masks the crops are cut around still come from the real frame). The code
image comes from ``Frame.instance_ids`` when the frame has them (the synthetic renderer's, exact),
else from the scene's per-point ground truth: each valid depth pixel back-projected and given the
id of the nearest ground-truth point within ``gt_radius`` (ScanNet-format scenes, whose loader
reads no 2D labels), then carried to the colour grid by nearest sampling. No stage that builds
the map (depth, lift, merge, voting, post-processing, scores) reads either.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from functools import cached_property
from typing import Annotated, Literal

import numpy as np
import torch
from torch import Tensor

from ovmap.data.types import Frame, FrameSource, Scene
from ovmap.embed.clip import ClipEncoder
from ovmap.errors import InputError
from ovmap.ops.camera import unproject_depth
from ovmap.ops.image import resample_labels
from ovmap.utils.params import Metres, Range, checked, choices

FiniteNonNegative = Annotated[float, Range(ge=0, finite=True)]

TARGET = "ovmap.embed.simulated.SimulatedEncoder"
"""The ``_target_`` of ``embed=simulated``'s encoder node."""

PAD_CODE = 0xFFFFFF
"""The code of white (255, 255, 255): padding, not part of the crop (MaskClustering's squares)."""

ClassList = Literal["scannet200"]
CLASS_LISTS = choices(ClassList)
"""``classes=``: the vocabulary and the ids of the ground truth's labels (the synthetic and
ScanNet-format scenes are labelled with ScanNet200 ids)."""

_WORD = re.compile(r"[a-z0-9]+")


def _words(text: str) -> tuple[str, ...]:
    return tuple(_WORD.findall(text.lower()))


def _stem(word: str) -> str:
    """A trailing plural ``s`` dropped (``books`` → ``book``; ``glass`` and short words kept)."""
    return word[:-1] if len(word) > 3 and word.endswith("s") and not word.endswith("ss") else word


def _unit(seed: int, key: str, dim: int) -> Tensor:
    digest = hashlib.sha256(f"{seed}\x00{key}".encode()).digest()
    g = torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
    v = torch.randn(dim, generator=g, dtype=torch.float64)
    return v / v.norm()


class SimulatedEncoder(ClipEncoder):
    """CLIP's interface with features made from the ground truth (module doc for the model).

    Args:
        classes: the vocabulary and label ids (``scannet200``: its 200 classes).
        dim: C, the feature size.
        related: ρ, the text similarity of two names sharing a head.
        noise: the base noise rate (σ of a large, clean crop); 0 = exact features.
        small: how fast σ grows per halving of the dominant object's pixels below
            ``small_pixels``.
        small_pixels: pixels under which an object counts as small (32² by default).
        clutter: how fast σ grows with the share of the crop's annotated pixels held by other
            objects.
        seed: seeds the text vectors and every crop's noise.
        gt_radius: metres: a depth pixel takes the id of the nearest ground-truth point within
            it (scenes whose frames carry no ``instance_ids``).
        device: where ``encode_*`` return their tensors.
    """

    @checked("embed.encoder")
    def __init__(
        self,
        classes: ClassList = "scannet200",
        dim: Annotated[int, Range(ge=8)] = 512,
        related: Annotated[float, Range(ge=0, lt=1)] = 0.5,
        noise: FiniteNonNegative = 0.1,
        small: FiniteNonNegative = 1.0,
        small_pixels: Annotated[int, Range(ge=1)] = 1024,
        clutter: FiniteNonNegative = 2.0,
        seed: int = 0,
        gt_radius: Metres = 0.05,
        device: str = "cpu",
    ):
        self.classes = classes
        self.dim = int(dim)
        self.related = float(related)
        self.noise = float(noise)
        self.small = float(small)
        self.small_pixels = float(small_pixels)
        self.clutter = float(clutter)
        self.seed = int(seed)
        self.gt_radius = float(gt_radius)
        self.device = torch.device(device)
        self.image_size = math.ceil(math.sqrt(self.dim / 3))

    @classmethod
    def from_config(cls, node: Mapping, where: str = "the map's config") -> SimulatedEncoder:
        """The encoder a map's config names (``embed.encoder``), read as data: only this
        class's own keys, each a plain number or string (``_target_`` is checked by the
        caller's readback and not called).

        Raises:
            InputError: a value that is not a plain number / string of its key's kind.
        """
        kinds = {"classes": str, "device": str, "dim": int, "seed": int, "small_pixels": int}
        kwargs = {}
        for key in (
            "classes",
            "dim",
            "related",
            "noise",
            "small",
            "small_pixels",
            "clutter",
            "seed",
            "gt_radius",
        ):
            if key not in node:
                continue
            value, kind = node[key], kinds.get(key, float)
            ok = (
                isinstance(value, str)
                if kind is str
                else (
                    isinstance(value, int | float)
                    and not isinstance(value, bool)
                    and (kind is float or float(value).is_integer())
                )
            )
            if not ok:
                raise InputError(
                    f"{where}: embed.encoder.{key} must be a {kind.__name__}; got {value!r}"
                )
            kwargs[key] = int(value) if kind is int else value
        return cls(**kwargs)

    # ---- vocabulary and text -------------------------------------------------------------
    @cached_property
    def names(self) -> dict[int, str]:
        """Label id → class name of the vocabulary."""
        from eval.classes import scannet200_classes  # eval is a sibling package: import on use

        return {c.id: c.name for c in scannet200_classes()}

    @cached_property
    def _heads(self) -> tuple[str, ...]:
        heads = {_stem(_words(n)[-1]) for n in self.names.values() if _words(n)}
        return tuple(sorted((h for h in heads if len(h) >= 4), key=len, reverse=True))

    @cached_property
    def _vocabulary(self) -> dict[tuple[str, ...], str]:
        return {_words(n): n for n in self.names.values() if _words(n)}

    @cached_property
    def _class_matrix(self) -> Tensor:
        """(L, C) float64 text features of the vocabulary, in label-id order (the noise basis)."""
        return torch.stack([self.text_vector(n) for n in self.names.values()])

    def head(self, name: str) -> str:
        """The head noun of a class name (module doc).

        Example:
            >>> enc = SimulatedEncoder()
            >>> [enc.head(n) for n in ("office chair", "armchair", "books", "coffee table")]
            ['chair', 'chair', 'book', 'table']
        """
        words = _words(name)
        if not words:
            return ""
        last = _stem(words[-1])
        return next((h for h in self._heads if h != last and last.endswith(h)), last)

    def class_name(self, text: str) -> str:
        """The vocabulary name a text (a prompt, a query) speaks of; the text itself when it
        names none.

        Example:
            >>> SimulatedEncoder().class_name("a coffee table in a scene")
            'coffee table'
        """
        words = _words(text)
        best: tuple[str, ...] = ()
        for n in range(len(words), 0, -1):
            for start in range(len(words) - n + 1):
                if words[start : start + n] in self._vocabulary:
                    best = words[start : start + n]
                    break
            if best:
                break
        return self._vocabulary[best] if best else " ".join(words)

    def text_vector(self, name: str) -> Tensor:
        """(C,) float64 unit feature of a class name (module doc)."""
        a = math.sqrt(self.related) * _unit(self.seed, "head:" + self.head(name), self.dim)
        b = math.sqrt(1.0 - self.related) * _unit(self.seed, "name:" + name, self.dim)
        v = a + b
        return v / v.norm()

    @torch.no_grad()
    def encode_text(self, texts: list[str]) -> Tensor:
        if not texts:
            return torch.zeros((0, self.dim), dtype=torch.float32, device=self.device)
        rows = [self.text_vector(self.class_name(t)) for t in texts]
        return torch.stack(rows).to(self.device, torch.float32)

    # ---- images ----------------------------------------------------------------------------
    def crop_feature(self, crop: Tensor) -> Tensor:
        """(C,) float64 feature of a ground-truth code crop (module doc), not normalised."""
        if crop.ndim != 3 or crop.shape[2] != 3 or crop.dtype != torch.uint8:
            raise InputError(f"crop must be (h, w, 3) uint8; got {tuple(crop.shape)} {crop.dtype}")
        c = crop.cpu().to(torch.int64)
        codes = (c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)).reshape(-1)
        codes = codes[codes != PAD_CODE]
        out = torch.zeros(self.dim, dtype=torch.float64)
        if codes.numel() == 0:
            return out
        ids, counts = torch.unique(codes[codes > 0], return_counts=True)
        if ids.numel():
            share = counts.double() / codes.numel()
            for gid, w in zip(ids.tolist(), share.tolist()):
                out += w * self._class_vector(gid // 1000)
            dom = int(counts.max())
            spread = 1.0 - dom / float(counts.sum())
            tiny = max(0.0, math.log2(self.small_pixels / dom))
        else:  # nothing annotated in the crop: noise alone
            spread, tiny = 1.0, max(0.0, math.log2(self.small_pixels))
        sigma = self.noise * (1.0 + self.small * tiny + self.clutter * spread)
        if sigma > 0:
            digest = hashlib.sha256(
                f"{self.seed}\x00{tuple(crop.shape)}".encode() + crop.cpu().numpy().tobytes()
            ).digest()
            g = torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))
            basis = self._class_matrix
            out += sigma * (torch.randn(basis.shape[0], generator=g, dtype=torch.float64) @ basis)
        return out

    def _class_vector(self, label_id: int) -> Tensor:
        name = self.names.get(label_id)
        return self.text_vector(name if name is not None else f"label {label_id}")

    def preprocess(self, crop: Tensor) -> Tensor:
        s = self.image_size
        flat = torch.zeros(3 * s * s, dtype=torch.float32)
        flat[: self.dim] = self.crop_feature(crop).to(torch.float32)
        return flat.reshape(3, s, s)

    @torch.no_grad()
    def encode_images(self, images: Tensor) -> Tensor:
        f = images.reshape(images.shape[0], -1)[:, : self.dim].to(self.device, torch.float32)
        return torch.nn.functional.normalize(f, dim=-1)

    # ---- the ground truth handed to the crops ----------------------------------------------
    def crop_source(self, scene: Scene) -> Scene:
        """The scene with each frame's colour replaced by its ground-truth code image."""
        return dataclasses.replace(scene, frames=GroundTruthFrames(scene, self.gt_radius))


class GroundTruthFrames(FrameSource):
    """A scene's frames with their colour replaced by the ground-truth code image (module doc).

    Args:
        scene: the scene; its frames with ``instance_ids``, or its per-point ``gt``.
        radius: metres, the nearest-point lookup's reach (frames without ``instance_ids``).

    Raises (on load):
        InputError: a frame without ``instance_ids`` in a scene without ground truth, or an id
            too large for 24 bits.
    """

    def __init__(self, scene: Scene, radius: float = 0.05):
        self.scene = scene
        self.radius = float(radius)
        self.threadsafe_load = False
        self._recent: list[tuple[Frame, Frame]] = []

    def __len__(self) -> int:
        return len(self.scene.frames)

    @cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        return cKDTree(self.scene.points.detach().cpu().double().numpy())

    def instance_image(self, frame: Frame) -> Tensor:
        """(H, W) int64 ground-truth instance id per depth pixel of ``frame`` (0 = none)."""
        if frame.instance_ids is not None:
            return frame.instance_ids.cpu().to(torch.int64)
        gt = self.scene.gt
        if gt is None:
            raise InputError(
                f"embed=simulated needs the ground truth: frame {frame.name} of scene "
                f"{self.scene.name} has no instance_ids and the scene has no per-point gt "
                "(the simulated encoder is for benchmark scenes; use embed=clip on real data)"
            )
        depth = frame.depth.cpu().double()
        valid = depth > 0
        world = unproject_depth(
            depth[None], frame.K.cpu().double(), frame.cam_to_world.cpu().double()[None]
        )[0][valid].numpy()
        dist, idx = self._tree.query(world, k=1, distance_upper_bound=self.radius, workers=1)
        ids = np.zeros(world.shape[0], dtype=np.int64)
        hit = np.isfinite(dist)
        ids[hit] = gt.instance_ids.cpu().numpy()[idx[hit]]
        out = torch.zeros(depth.shape, dtype=torch.int64)
        out[valid] = torch.from_numpy(ids)
        return out

    def real_frame(self, frame: Frame) -> Frame:
        """The scene's own frame of a code frame this source gave (one of the last few)."""
        for code, real in self._recent:
            if code is frame:
                return real
        raise InputError(f"frame {frame.name} is not one of the last code frames loaded")

    def load(self, i: int) -> Frame:
        frame = self.scene.frames[i]
        ids = self.instance_image(frame)
        if frame.color_size != tuple(ids.shape):
            ids = resample_labels(ids, frame.color_size, frame.K, frame.color_K)
        if ids.numel() and int(ids.max()) >= PAD_CODE:
            raise InputError(
                f"frame {frame.name} of scene {self.scene.name}: ground-truth id {int(ids.max())} "
                "does not fit the simulated encoder's 24-bit code"
            )
        code = torch.stack([ids & 255, (ids >> 8) & 255, (ids >> 16) & 255], -1).to(torch.uint8)
        out = dataclasses.replace(frame, rgb=code)
        self._recent = [(out, frame), *self._recent[:3]]
        return out

    def poses(self) -> Tensor:
        return self.scene.frames.poses()

    def intrinsics(self) -> Tensor:
        return self.scene.frames.intrinsics()


__all__: Sequence[str] = ("PAD_CODE", "GroundTruthFrames", "SimulatedEncoder")
