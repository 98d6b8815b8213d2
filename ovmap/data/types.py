"""Core data types that travel between loaders, stages and the evaluator (DESIGN.md, "Core types").

Conventions (DESIGN.md): depth is float32 metres with 0 = invalid; poses are 4×4 camera-to-world
in OpenCV camera axes (x right, y down, z forward); intrinsics K are 3×3 in pixel units with
u = column, v = row and pixel centres at integer coordinates. Shape letters: H, W image;
N scene points; F mesh faces; M 2D masks in a frame.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ovmap.errors import InputError


def _shape(t: Tensor) -> tuple[int, ...]:
    return tuple(t.shape)


def check_tensor(
    name: str,
    value: object,
    shape: Sequence[int | None],
    dtypes: Sequence[torch.dtype] | None = None,
    where: str = "",
) -> Tensor:
    """Checks that ``value`` is a tensor of ``shape`` (None = any size) and one of ``dtypes``.

    Raises:
        InputError: naming ``name``, the expected shape/dtype and what came.

    Example:
        >>> check_tensor("depth", torch.zeros(2, 3), (None, None), (torch.float32,)).shape
        torch.Size([2, 3])
    """
    prefix = f"{where}: " if where else ""
    letters = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if not isinstance(value, Tensor):
        raise InputError(
            f"{prefix}{name} must be a torch.Tensor {letters}; got {type(value).__name__}"
        )
    if value.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, value.shape, strict=True)
    ):
        raise InputError(f"{prefix}{name} must have shape {letters}; got {_shape(value)}")
    if dtypes is not None and value.dtype not in dtypes:
        names = " or ".join(str(d).removeprefix("torch.") for d in dtypes)
        raise InputError(
            f"{prefix}{name} must be {names}; got {str(value.dtype).removeprefix('torch.')}"
        )
    return value


_FLOATS = (torch.float32, torch.float64)
_INTS = (torch.int16, torch.int32, torch.int64, torch.uint8)


class LazyImage:
    """A colour image decoded on first use, whose size (from the file header) is known before.

    Loaders give frames one of these as ``rgb`` so that a run that never looks at colour (masks
    precomputed, no CLIP crops, no pictures) never decodes it: ``Frame.color_size`` answers
    from the header, ``Frame.rgb`` decodes once and keeps the tensor.

    Args:
        size: (H, W) the image has (read from its header).
        load: returns the decoded (H, W, 3) uint8 tensor.
        where: what to name in an error (the file).

    Example:
        >>> img = LazyImage((2, 3), lambda: torch.zeros(2, 3, 3, dtype=torch.uint8))
        >>> img.size, img.decode().shape
        ((2, 3), torch.Size([2, 3, 3]))
    """

    def __init__(self, size: tuple[int, int], load: Callable[[], Tensor], where: str = ""):
        self.size = (int(size[0]), int(size[1]))
        if self.size[0] < 1 or self.size[1] < 1:
            raise InputError(f"{where or 'colour image'}: size must be positive; got {size}")
        self._load = load
        self.where = where

    def decode(self) -> Tensor:
        """The decoded image; raises ``InputError`` when it is not the size its header gave."""
        rgb = check_tensor("rgb", self._load(), (None, None, 3), (torch.uint8,), self.where)
        if tuple(rgb.shape[:2]) != self.size:
            raise InputError(
                f"{self.where or 'colour image'}: decoded to {tuple(rgb.shape[:2])} (H×W), "
                f"but its header said {self.size}"
            )
        return rgb


class _ColourField:
    """``Frame.rgb``: a tensor, or a ``LazyImage`` that is decoded (once) when first read."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.slot = "_" + name

    def __get__(self, obj: object, owner: type | None = None) -> Tensor:
        if obj is None:  # asked for a class default by ``dataclass``: there is none
            raise AttributeError(self.slot)
        value = obj.__dict__[self.slot]
        if isinstance(value, LazyImage):
            value = obj.__dict__[self.slot] = value.decode()
        return value

    def __set__(self, obj: object, value: Tensor | LazyImage) -> None:
        obj.__dict__[self.slot] = value


@dataclass
class Frame:
    """One posed RGB-D frame.

    Colour and depth may have different resolutions (ScanNet: 1296×968 colour, 640×480 depth);
    ``K`` always belongs to ``depth`` and ``rgb_K`` to ``rgb`` when the sizes differ.

    Attributes:
        rgb: (Hc, Wc, 3) uint8 colour image. May be given as a ``LazyImage`` (the loaders do):
            it is then decoded the first time ``rgb`` is read, and ``color_size`` (which needs
            no decoding) is what size checks use.
        depth: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) float32 intrinsics of ``depth``.
        cam_to_world: (4, 4) float32 camera-to-world pose, OpenCV camera axes.
        index: position of the frame in its scene's frame sequence (after any stride).
        name: file stem of the frame (``"000120"``), used to find per-frame files such as
            precomputed 2D masks; defaults to the zero-padded index.
        rgb_K: (3, 3) float32 intrinsics of ``rgb``; None when ``rgb`` has ``depth``'s size
            and ``K`` serves both.
        instance_ids: (H, W) int64 ground-truth instance id per depth pixel
            (``label_id * 1000 + instance``, 0 = none), only for synthetic scenes.
    """

    rgb: Tensor = _ColourField()  # type: ignore[assignment]  # a Tensor, or a LazyImage
    depth: Tensor
    K: Tensor
    cam_to_world: Tensor
    index: int
    name: str = ""
    rgb_K: Tensor | None = None
    instance_ids: Tensor | None = None

    def __post_init__(self) -> None:
        where = f"frame {self.index}"
        if not self.color_is_lazy:
            check_tensor("rgb", self.rgb, (None, None, 3), (torch.uint8,), where)
        check_tensor("depth", self.depth, (None, None), (torch.float32,), where)
        check_tensor("K", self.K, (3, 3), _FLOATS, where)
        check_tensor("cam_to_world", self.cam_to_world, (4, 4), _FLOATS, where)
        if self.color_size != _shape(self.depth) and self.rgb_K is None:
            raise InputError(
                f"{where}: rgb {self.color_size} and depth {_shape(self.depth)} differ in size, "
                "so rgb_K (the colour intrinsics) is required"
            )
        if self.rgb_K is not None:
            check_tensor("rgb_K", self.rgb_K, (3, 3), _FLOATS, where)
        if self.instance_ids is not None:
            check_tensor("instance_ids", self.instance_ids, _shape(self.depth), _INTS, where)
        if not self.name:
            self.name = f"{self.index:06d}"

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the depth image."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    @property
    def color_K(self) -> Tensor:
        """(3, 3) intrinsics of ``rgb``."""
        return self.K if self.rgb_K is None else self.rgb_K

    @property
    def color_is_lazy(self) -> bool:
        """Whether ``rgb`` is a ``LazyImage`` not decoded yet."""
        return isinstance(self.__dict__["_rgb"], LazyImage)

    @property
    def color_size(self) -> tuple[int, int]:
        """(Hc, Wc) of the colour image, without decoding it."""
        value = self.__dict__["_rgb"]
        if isinstance(value, LazyImage):
            return value.size
        return int(value.shape[0]), int(value.shape[1])

    def to(self, device: torch.device | str) -> Frame:
        """This frame with its tensors on ``device`` (itself when they already are). Colour
        not decoded yet stays so: it is decoded, then moved, when first read."""
        device = torch.device(device)
        if self.depth.device == device:
            return self
        colour = self.__dict__["_rgb"]
        if isinstance(colour, LazyImage):
            lazy = colour
            colour = LazyImage(lazy.size, lambda: lazy.decode().to(device), lazy.where)
        else:
            colour = colour.to(device)
        return dataclasses.replace(
            self,
            rgb=colour,
            depth=self.depth.to(device),
            K=self.K.to(device),
            cam_to_world=self.cam_to_world.to(device),
            rgb_K=None if self.rgb_K is None else self.rgb_K.to(device),
            instance_ids=None if self.instance_ids is None else self.instance_ids.to(device),
        )


class FrameSource(abc.ABC):
    """Lazy, indexable sequence of frames: frames are read on demand, never all held in memory.

    Subclasses implement ``__len__`` and ``load(i)``; ``poses()`` and ``intrinsics()`` may be
    overridden to answer without decoding images (batched ops such as synthetic depth need only
    the cameras).

    Attributes:
        threadsafe_load: whether ``load`` may run in worker threads, several at once: it only
            reads and decodes files (which releases the GIL) and does no heavy torch work (torch
            ops from several threads would each start their own intra-op threads). The
            pipelines then read frames ahead while the previous batch is computed.
    """

    threadsafe_load: bool = False

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def load(self, i: int) -> Frame:
        """Reads frame ``i`` (0 <= i < len(self))."""

    def __getitem__(self, i: int) -> Frame:
        if not isinstance(i, int | torch.SymInt) or isinstance(i, bool):
            raise InputError(f"frame index must be an int; got {type(i).__name__}")
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return self.load(i)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.load(i)

    def poses(self) -> Tensor:
        """(T, 4, 4) camera-to-world of every frame (default: loads each frame)."""
        return torch.stack([self.load(i).cam_to_world for i in range(len(self))])

    def intrinsics(self) -> Tensor:
        """(T, 3, 3) depth intrinsics of every frame (default: loads each frame)."""
        return torch.stack([self.load(i).K for i in range(len(self))])

    def subset(self, indices: Sequence[int]) -> FrameSource:
        """A lazy view of some frames (e.g. ``range(0, len(src), 10)`` for a stride of 10).

        Frames keep their own ``index`` and ``name``.
        """
        return SubsetFrameSource(self, indices)


class SubsetFrameSource(FrameSource):
    """A lazy view of selected frames of another source."""

    def __init__(self, source: FrameSource, indices: Sequence[int]):
        n = len(source)
        self.indices = [int(i) for i in indices]
        bad = [i for i in self.indices if not 0 <= i < n]
        if bad:
            raise InputError(f"frame indices {bad[:5]} out of range for {n} frames")
        self.source = source

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def threadsafe_load(self) -> bool:  # type: ignore[override]
        return self.source.threadsafe_load

    def load(self, i: int) -> Frame:
        return self.source.load(self.indices[i])

    def poses(self) -> Tensor:
        return self.source.poses()[self.indices]

    def intrinsics(self) -> Tensor:
        return self.source.intrinsics()[self.indices]


class ListFrameSource(FrameSource):
    """Frames held in a list (tests, tiny scenes) or made by a callable ``make(i) -> Frame``."""

    def __init__(
        self,
        frames: Sequence[Frame] | None = None,
        *,
        length: int = 0,
        make: Callable[[int], Frame] | None = None,
    ):
        if (frames is None) == (make is None):
            raise InputError("ListFrameSource takes either frames or make (with length)")
        self._frames = list(frames) if frames is not None else None
        self._make = make
        self._length = len(self._frames) if self._frames is not None else int(length)

    def __len__(self) -> int:
        return self._length

    @property
    def threadsafe_load(self) -> bool:  # type: ignore[override]
        return self._frames is not None  # held frames: nothing to do; ``make`` may be anything

    def load(self, i: int) -> Frame:
        if self._frames is not None:
            return self._frames[i]
        assert self._make is not None
        return self._make(i)


@dataclass
class GroundTruth:
    """Per-point ground truth of a scene.

    Attributes:
        instance_ids: (N,) int64 ``label_id * 1000 + instance`` per point, 0 = unannotated.
    """

    instance_ids: Tensor

    def __post_init__(self) -> None:
        check_tensor("gt.instance_ids", self.instance_ids, (None,), (torch.int64,))
        if (self.instance_ids < 0).any():
            raise InputError("gt.instance_ids must be >= 0 (0 = unannotated)")

    @property
    def label_ids(self) -> Tensor:
        """(N,) int64 class id per point (0 = unannotated)."""
        return self.instance_ids // 1000

    def to(self, device: torch.device | str) -> GroundTruth:
        """This ground truth on ``device``."""
        return GroundTruth(self.instance_ids.to(device))


@dataclass
class Scene:
    """A reconstructed scene and its posed frames.

    Attributes:
        name: scene id (``scene0011_00``, ``office0``, ``synthetic_s0``).
        points: (N, 3) float32 metres, world frame (mesh vertices or cloud points).
        colors: (N, 3) uint8 per-point colour.
        faces: (F, 3) int64 mesh triangles indexing ``points``; None for a bare cloud.
        frames: the posed RGB-D frames.
        gt: per-point ground truth, None when the scene has none.
        superpoints: (N,) int64 precomputed segment id per point (ScanNet's segs.json), or None.
        meta: free-form provenance (generator preset, source files, ...).
    """

    name: str
    points: Tensor
    colors: Tensor
    faces: Tensor | None
    frames: FrameSource
    gt: GroundTruth | None = None
    superpoints: Tensor | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"scene {self.name}"
        check_tensor("points", self.points, (None, 3), (torch.float32,), where)
        n = self.points.shape[0]
        if n == 0:
            raise InputError(f"{where}: the scene cloud is empty (0 points)")
        check_tensor("colors", self.colors, (n, 3), (torch.uint8,), where)
        if self.faces is not None:
            check_tensor("faces", self.faces, (None, 3), (torch.int64,), where)
            if self.faces.numel() and (int(self.faces.min()) < 0 or int(self.faces.max()) >= n):
                raise InputError(f"{where}: faces index outside 0..{n - 1}")
        if not isinstance(self.frames, FrameSource):
            raise InputError(
                f"{where}: frames must be a FrameSource; got {type(self.frames).__name__}"
            )
        if self.gt is not None and self.gt.instance_ids.shape[0] != n:
            raise InputError(
                f"{where}: gt.instance_ids has {self.gt.instance_ids.shape[0]} entries "
                f"but the scene has {n} points"
            )

        if self.superpoints is not None:
            check_tensor("superpoints", self.superpoints, (n,), (torch.int64,), where)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def to(self, device: torch.device | str) -> Scene:
        """This scene with its cloud, mesh, superpoints and GT on ``device`` (itself when they
        already are).

        The frames stay with their source, which reads them on the CPU as they are asked for;
        pipelines move each batch (``Frame.to``) so that no scene's frames are ever all held.
        """
        device = torch.device(device)
        if self.points.device == device:
            return self

        def move(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.to(device)

        return dataclasses.replace(
            self,
            points=self.points.to(device),
            colors=self.colors.to(device),
            faces=move(self.faces),
            gt=None if self.gt is None else self.gt.to(device),
            superpoints=move(self.superpoints),
        )


@dataclass
class SceneStream:
    """A scene's frames without its cloud: what live mapping without a prior reads
    (``Dataset.stream``), so a bag or a folder is not fused into a mesh first.

    Attributes:
        name: scene id.
        frames: the posed RGB-D frames, read as they are asked for.
        meta: provenance; ``meta["root"]`` is where ``segmenter=precomputed`` looks for masks.
    """

    name: str
    frames: FrameSource
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.frames, FrameSource):
            raise InputError(
                f"scene {self.name}: frames must be a FrameSource; got {type(self.frames).__name__}"
            )


@dataclass
class Masks2D:
    """Class-agnostic 2D masks of one frame as a label image.

    Attributes:
        labels: (H, W) int32, 0 = no mask, 1..M = mask id.
        scores: (M,) float32 confidence of each mask (index i ↔ id i + 1).
    """

    labels: Tensor
    scores: Tensor
    grids: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    """Memo of ``labels`` moved onto other pixel grids (``ovmap.stages.lift.labels_on_depth_grid``
    fills it, e.g. in the read-ahead threads), keyed by the grid's size and intrinsics."""

    def __post_init__(self) -> None:
        check_tensor("labels", self.labels, (None, None), (torch.int32,))
        check_tensor("scores", self.scores, (None,), (torch.float32,))
        low, top = (int(v) for v in torch.aminmax(self.labels)) if self.labels.numel() else (0, 0)
        if low < 0:
            raise InputError("labels must be >= 0 (0 = no mask)")
        if top > self.scores.shape[0]:
            raise InputError(
                f"labels use ids up to {top} but only {self.scores.shape[0]} scores were given"
            )

    @property
    def num_masks(self) -> int:
        """M, the number of masks (ids 1..M; an id may cover no pixel)."""
        return int(self.scores.shape[0])

    def to(self, device: torch.device | str) -> Masks2D:
        """These masks on ``device`` (themselves when they already are)."""
        device = torch.device(device)
        if self.labels.device == device:
            return self
        return Masks2D(self.labels.to(device), self.scores.to(device))

    @classmethod
    def from_binary(cls, masks: Tensor, scores: Tensor) -> Masks2D:
        """Paints (M, H, W) bool masks into a label image; where masks overlap the higher score
        wins (ties: the later mask), like OV-MAP's CropFormer export.

        Example:
            >>> m = torch.zeros(2, 2, 3, dtype=torch.bool); m[0, :, :2] = True; m[1, :, 1:] = True
            >>> Masks2D.from_binary(m, torch.tensor([0.9, 0.5])).labels.tolist()
            [[1, 1, 2], [1, 1, 2]]
        """
        check_tensor("masks", masks, (None, None, None), (torch.bool,))
        check_tensor("scores", scores, (masks.shape[0],), _FLOATS)
        labels = torch.zeros(masks.shape[1:], dtype=torch.int32, device=masks.device)
        order = torch.sort(scores, stable=True).indices  # ascending: high scores painted last
        for m in order.tolist():
            labels[masks[m]] = m + 1
        return cls(labels=labels, scores=scores.to(torch.float32))

    def to_binary(self) -> Tensor:
        """(M, H, W) bool, one plane per mask id."""
        ids = torch.arange(1, self.num_masks + 1, device=self.labels.device, dtype=torch.int32)
        return self.labels.unsqueeze(0) == ids.view(-1, 1, 1)
