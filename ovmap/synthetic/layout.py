"""Procedural room layout: furniture groups against walls, stacked and touching objects, wall items."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ovmap.synthetic import objects as ob
from ovmap.synthetic.objects import ObjectSpec, Surface
from ovmap.synthetic.presets import SyntheticPreset

FLOOR, WALL = 0, -1
"""``PlacedObject.support`` of an object standing on the floor / hanging on a wall."""

_TOL = 1e-4  # metres of overlap still counted as touching


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


@dataclass
class PlacedObject:
    """An object instance in the room.

    Attributes:
        instance: instance number 1..K, unique in the scene.
        spec: class, parts and surfaces in the object's local frame.
        yaw: rotation about +z of the local frame, radians.
        position: (3,) world position of the local origin (footprint centre, bottom), metres.
        support: instance it rests on, ``FLOOR`` (0) or ``WALL`` (-1).
        wall: index of the wall it stands against or hangs on, None when free-standing.
    """

    instance: int
    spec: ObjectSpec
    yaw: float
    position: np.ndarray
    support: int = FLOOR
    wall: int | None = None

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """Maps (n, 3) local points to (n, 3) world points, metres."""
        local = np.asarray(local, np.float64).reshape(-1, 3)
        out = np.empty_like(local)
        out[:, :2] = local[:, :2] @ _rot(self.yaw).T + self.position[:2]
        out[:, 2] = local[:, 2] + self.position[2]
        return out

    def part_aabbs(self) -> np.ndarray:
        """(P, 2, 3) world axis-aligned boxes (min, max) of the parts (conservative under yaw)."""
        lo = np.array([p.lo for p in self.spec.parts])
        hi = np.array([p.hi for p in self.spec.parts])
        pick = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8, 3)
        corners = np.where(pick[None] == 0, lo[:, None], hi[:, None])  # (P, 8, 3)
        world = self.to_world(corners.reshape(-1, 3)).reshape(-1, 8, 3)
        return np.stack([world.min(1), world.max(1)], 1)

    @property
    def aabb(self) -> np.ndarray:
        """(2, 3) world axis-aligned box of the whole object, metres."""
        boxes = self.part_aabbs()
        return np.stack([boxes[:, 0].min(0), boxes[:, 1].max(0)])


@dataclass
class Layout:
    """A furnished room spanning [0, W] × [0, D] with walls up to height H.

    Attributes:
        size: (3,) W, D, H in metres.
        objects: the placed objects, ``objects[k].instance == k + 1``.
        contacts: (a, b, kind) relations between instances: ``"on"`` (a rests on b),
            ``"against"`` (a's side touches b).
        reserved: (R, 2, 3) boxes kept free of furniture (in front of doors).
    """

    size: np.ndarray
    objects: list[PlacedObject]
    contacts: list[tuple[int, int, str]] = field(default_factory=list)
    reserved: list[np.ndarray] = field(default_factory=list)


def _overlaps(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether (2, 3) boxes overlap with positive volume after growing ``a`` by ``margin`` in x, y."""
    grow = np.array([margin, margin, 0.0])
    inter = np.minimum(a[1] + grow, b[1]) - np.maximum(a[0] - grow, b[0])
    return bool((inter > _TOL).all())


class _Placer:
    """Places objects one group at a time, refusing any that would interpenetrate."""

    def __init__(self, rng: np.random.Generator, size: np.ndarray):
        self.rng = rng
        self.size = size
        self.objects: list[PlacedObject] = []
        self.contacts: list[tuple[int, int, str]] = []
        self.reserved: list[np.ndarray] = []

    @property
    def count(self) -> int:
        return len(self.objects)

    # -- frames
    def wall_frame(self, wall: int) -> tuple[float, np.ndarray, float]:
        """(yaw, start xy, length) of a wall; local +y of the frame points into the wall."""
        w, d = self.size[0], self.size[1]
        return [
            (math.pi, np.array([w, 0.0]), w),
            (-math.pi / 2, np.array([w, d]), d),
            (0.0, np.array([0.0, d]), w),
            (math.pi / 2, np.array([0.0, 0.0]), d),
        ][wall]

    def _free(self, obj: PlacedObject, margin: float = 0.0, ignore: tuple[int, ...] = ()) -> bool:
        box = obj.aabb
        if (box[0, :2] < -_TOL).any() or (box[1, :2] > self.size[:2] + _TOL).any():
            return False
        if box[1, 2] > self.size[2] - 0.05:
            return False
        others = [o.aabb for o in self.objects if o.instance not in ignore]
        if any(_overlaps(box, b, margin) for b in others):
            return False
        return not (obj.support == FLOOR and any(_overlaps(box, r) for r in self.reserved))

    def _commit(self, objs: list[PlacedObject]) -> list[PlacedObject]:
        for o in objs:
            o.instance = self.count + 1
            self.objects.append(o)
        return objs

    # -- placement
    def wall_group(
        self,
        members: list[tuple[ObjectSpec, float, float, float, float]],
        *,
        margin: float = 0.05,
        mount: bool = False,
        s_choice: Callable[[float], float] | None = None,
        attempts: int = 60,
    ) -> list[PlacedObject] | None:
        """Places ``members`` (spec, lx, ly, z, local yaw) given in a wall frame (x along the wall,
        y < 0 into the room) at a random wall and offset; the first member is the anchor."""
        for _ in range(attempts):
            wall = int(self.rng.integers(4))
            yaw, start, length = self.wall_frame(wall)
            s = s_choice(length) if s_choice else float(self.rng.uniform(0, length))
            origin = start + _rot(yaw) @ np.array([s, 0.0])
            objs = []
            for spec, lx, ly, z, lyaw in members:
                xy = origin + _rot(yaw) @ np.array([lx, ly])
                objs.append(
                    PlacedObject(
                        0,
                        spec,
                        yaw + lyaw,
                        np.array([xy[0], xy[1], z]),
                        WALL if mount else FLOOR,
                        wall,
                    )
                )
            if all(self._free(o, margin) for o in objs) and not self._self_overlap(objs):
                return self._commit(objs)
        return None

    @staticmethod
    def _self_overlap(objs: list[PlacedObject]) -> bool:
        boxes = [o.aabb for o in objs]
        return any(
            _overlaps(boxes[i], boxes[j])
            for i in range(len(boxes))
            for j in range(i + 1, len(boxes))
        )

    def free_group(
        self, members, *, margin: float, attempts: int = 60
    ) -> list[PlacedObject] | None:
        """Places ``members`` (spec, lx, ly, z, local yaw) around a random point of the floor."""
        w, d = self.size[0], self.size[1]
        for _ in range(attempts):
            centre = self.rng.uniform([0.3 * w, 0.3 * d], [0.7 * w, 0.7 * d])
            yaw = float(self.rng.integers(4)) * math.pi / 2
            objs = []
            for spec, lx, ly, z, lyaw in members:
                xy = centre + _rot(yaw) @ np.array([lx, ly])
                objs.append(PlacedObject(0, spec, yaw + lyaw, np.array([xy[0], xy[1], z])))
            if all(self._free(o, margin) for o in objs) and not self._self_overlap(objs):
                return self._commit(objs)
        return None

    def on_surface(
        self,
        parent: PlacedObject,
        surface: Surface,
        specs: list[ObjectSpec],
        *,
        touching: bool = False,
        align: str = "back",
        inset: float = 0.03,
        lyaw: float = 0.0,
    ) -> list[PlacedObject]:
        """Puts a row of objects on ``surface`` of ``parent`` (x along the row), each resting on it;
        with ``touching`` neighbours touch side by side. Returns the ones that fitted."""
        widths = np.array([s.size[0] for s in specs])
        span = surface.x1 - surface.x0 - 2 * inset
        gaps = np.zeros(len(specs)) if touching else self.rng.uniform(0.03, 0.12, len(specs))
        while len(specs) and widths.sum() + gaps[1:].sum() > span:
            specs, widths, gaps = specs[:-1], widths[:-1], gaps[:-1]
        if not specs:
            return []
        slack = span - widths.sum() - gaps[1:].sum()
        x = surface.x0 + inset + float(self.rng.uniform(0, slack))
        placed = []
        for k, spec in enumerate(specs):
            if k:
                x += gaps[k]
            w, d, h = spec.size
            if h > surface.clearance - 0.01:
                x += w
                continue
            depth_room = surface.y1 - surface.y0 - d
            if depth_room < 0:
                x += w
                continue
            if align == "back":
                y = surface.y1 - d / 2 - min(inset, depth_room)
            elif align == "front":
                y = surface.y0 + d / 2 + min(inset, depth_room)
            else:
                y = surface.y0 + d / 2 + float(self.rng.uniform(0, depth_room))
            pos = parent.to_world(np.array([[x + w / 2, y, surface.z]]))[0]
            obj = PlacedObject(0, spec, parent.yaw + lyaw, pos, parent.instance, None)
            x += w
            if self._free(obj, 0.0, ignore=(parent.instance,)):
                self._commit([obj])
                self.contacts.append((obj.instance, parent.instance, "on"))
                if touching and placed and _overlaps(placed[-1].aabb, obj.aabb, 2 * _TOL):
                    self.contacts.append((obj.instance, placed[-1].instance, "against"))
                placed.append(obj)
        return placed


# ---------------------------------------------------------------- groups


def _back(spec: ObjectSpec, gap: float = 0.0) -> float:
    """Local y of an object whose back is ``gap`` from the wall (wall frame: y < 0 is the room)."""
    return -(gap + spec.size[1] / 2)


def _door(p: _Placer, budget: int) -> int:
    spec = ob.door(p.rng)
    got = p.wall_group([(spec, 0, _back(spec), 0.0, 0.0)], mount=True, margin=0.1)
    if not got:
        return 0
    (w, d, h), lo = spec.size, spec.lo
    # the swing area in front of the door, in the door's frame (front = -y), kept free
    swing = np.array(
        [
            [x, y, z]
            for x in (lo[0] - 0.1, lo[0] + w + 0.1)
            for y in (lo[1] - 0.9, lo[1] + d)
            for z in (0.0, h)
        ]
    )
    world = got[0].to_world(swing)
    p.reserved.append(np.stack([world.min(0), world.max(0)]))
    return 1


def _wall_item(maker: Callable, z_range: tuple[float, float]) -> Callable[[_Placer, int], int]:
    def place(p: _Placer, budget: int) -> int:
        spec = maker(p.rng)
        top = p.size[2] - 0.1 - spec.size[2]
        z = min(float(p.rng.uniform(*z_range)), top)
        got = p.wall_group([(spec, 0, _back(spec), z, 0.0)], mount=True, margin=0.1)
        return len(got or [])

    return place


def _desk(p: _Placer, budget: int) -> int:
    if budget < 4:
        return 0
    desk = ob.desk(p.rng)
    chair = ob.office_chair(p.rng)
    gap = float(p.rng.choice([0.0, 0.01, 0.02]))
    cy = -(gap + desk.size[1] + float(p.rng.uniform(0.1, 0.3)) + chair.size[1] / 2)
    members = [
        (desk, 0, _back(desk, gap), 0.0, 0.0),
        (chair, float(p.rng.uniform(-0.2, 0.2)), cy, 0.0, math.pi),
    ]
    got = p.wall_group(members)
    if not got:
        return 0
    top = desk.surfaces[0]
    n = 2 if budget >= 6 and p.rng.random() < 0.4 else 1
    monitors = p.on_surface(
        got[0], top, [ob.monitor(p.rng) for _ in range(n)], align="back", inset=0.1
    )
    used = 2 + len(monitors)
    front = Surface(top.x0, top.y0, top.x1, top.y0 + 0.3, top.z)
    extras = [ob.keyboard(p.rng)]
    if budget - used >= 3:
        extras.append(ob.book(p.rng, standing=False) if p.rng.random() < 0.6 else ob.bottle(p.rng))
    used += len(p.on_surface(got[0], front, extras, align="random", inset=0.1))
    return used


def _bed(p: _Placer, budget: int) -> int:
    if budget < 4:
        return 0
    bed, stand = ob.bed(p.rng), ob.nightstand(p.rng)
    side = float(p.rng.choice([-1.0, 1.0]))
    gap = float(p.rng.choice([0.0, 0.0, 0.03]))
    sx = side * (bed.size[0] / 2 + gap + stand.size[0] / 2)
    members = [(bed, 0, _back(bed), 0.0, 0.0), (stand, sx, _back(stand), 0.0, 0.0)]
    got = p.wall_group(members)
    if not got:
        return 0
    if gap == 0.0:
        p.contacts.append((got[1].instance, got[0].instance, "against"))
    used = 2
    used += len(p.on_surface(got[1], got[1].spec.surfaces[0], [ob.lamp(p.rng)], align="random"))
    n = min(2 if bed.size[0] > 1.2 else 1, budget - used)
    pillows = [ob.pillow(p.rng) for _ in range(n)]
    used += len(
        p.on_surface(
            got[0], bed.surfaces[0], pillows, touching=p.rng.random() < 0.6, align="back", inset=0.0
        )
    )
    return used


def _couch(p: _Placer, budget: int) -> int:
    if budget < 3:
        return 0
    couch = ob.couch(p.rng)
    tbl = ob.table(p.rng, "coffee table")
    ty = -(couch.size[1] + float(p.rng.uniform(0.35, 0.5)) + tbl.size[1] / 2)
    got = p.wall_group([(couch, 0, _back(couch), 0.0, 0.0), (tbl, 0, ty, 0.0, 0.0)])
    if not got:
        return 0
    used = 2
    n = int(min(p.rng.integers(1, 4), budget - used - 1))
    cushions = [ob.pillow(p.rng, "cushion", upright=True) for _ in range(max(n, 0))]
    placed = p.on_surface(
        got[0], couch.surfaces[0], cushions, touching=p.rng.random() < 0.5, align="back", inset=0.0
    )
    for c in placed:
        p.contacts.append((c.instance, got[0].instance, "against"))
    used += len(placed)
    if budget - used >= 1:
        thing = ob.book(p.rng, standing=False) if p.rng.random() < 0.5 else ob.bottle(p.rng)
        used += len(p.on_surface(got[1], tbl.surfaces[0], [thing], align="random", inset=0.1))
    return used


def _tv(p: _Placer, budget: int) -> int:
    if budget < 2:
        return 0
    stand, tv = ob.cabinet(p.rng, "tv stand"), ob.tv(p.rng)
    sy = _back(stand, 0.01)
    tv_y = sy + stand.size[1] / 2 - 0.04 - tv.size[1] / 2
    tv_x = float(p.rng.uniform(-0.2, 0.2)) * (stand.size[0] - tv.size[0])
    got = p.wall_group([(stand, 0, sy, 0.0, 0.0), (tv, tv_x, tv_y, stand.size[2], 0.0)])
    if not got:
        return 0
    got[1].support, got[1].wall = got[0].instance, None
    p.contacts.append((got[1].instance, got[0].instance, "on"))
    used = 2
    if budget >= 3 and p.rng.random() < 0.5:
        used += len(
            p.on_surface(got[0], stand.surfaces[0], [ob.box(p.rng, big=False)], align="random")
        )
    return used


def _shelf(p: _Placer, budget: int) -> int:
    if budget < 3:
        return 0
    name = "bookshelf" if p.rng.random() < 0.7 else "shelf"
    shelf = ob.bookshelf(p.rng, name)
    got = p.wall_group([(shelf, 0, _back(shelf), 0.0, 0.0)])
    if not got:
        return 0
    used = 1
    boards = shelf.surfaces[:-1]
    order = p.rng.permutation(len(boards))
    for k in order:
        if budget - used <= 0:
            break
        board = boards[k]
        if p.rng.random() < 0.2 and board.clearance > 0.25:
            used += len(p.on_surface(got[0], board, [ob.box(p.rng, big=False)], align="random"))
            continue
        n = int(min(p.rng.integers(2, 6), budget - used))
        books = [ob.book(p.rng, max_height=board.clearance - 0.02) for _ in range(n)]
        used += len(p.on_surface(got[0], board, books, touching=True, align="back", inset=0.01))
    return used


def _cabinet(p: _Placer, budget: int) -> int:
    if budget < 2:
        return 0
    cab = ob.cabinet(p.rng, "cabinet")
    members = [(cab, 0, _back(cab), 0.0, 0.0)]
    side = float(p.rng.choice([-1.0, 1.0]))
    beside = None
    if budget >= 3:
        beside = ob.bin_(p.rng) if p.rng.random() < 0.5 else ob.trash_can(p.rng)
        members.append((beside, side * (cab.size[0] + beside.size[0]) / 2, _back(beside), 0.0, 0.0))
    got = p.wall_group(members)
    if not got:
        return 0
    if beside is not None:
        p.contacts.append((got[1].instance, got[0].instance, "against"))
    used = len(got)
    if budget - used >= 1 and cab.size[2] < 1.2:
        thing = ob.box(p.rng, big=False) if p.rng.random() < 0.6 else ob.plant(p.rng)
        used += len(p.on_surface(got[0], cab.surfaces[0], [thing], align="random"))
    return used


def _table(p: _Placer, budget: int) -> int:
    if budget < 3:
        return 0
    tbl = ob.table(p.rng, "table")
    n_chairs = int(min(p.rng.integers(2, 5), budget - 1))
    w, d = tbl.size[0], tbl.size[1]
    members = [(tbl, 0.0, 0.0, 0.0, 0.0)]
    seats = [(0.0, -1.0), (0.0, 1.0), (-1.0, 0.0), (1.0, 0.0)]
    for sx, sy in seats[:n_chairs]:
        c = ob.chair(p.rng)
        out = float(p.rng.uniform(0.08, 0.2)) + c.size[1] / 2
        x = sx * (w / 2 + out) + (0 if sx else float(p.rng.uniform(-0.2, 0.2)) * w)
        y = sy * (d / 2 + out)
        yaw = math.atan2(-sx, sy) + float(p.rng.normal(0, math.radians(6)))  # back away from table
        members.append((c, x, y, 0.0, yaw))
    got = p.free_group(members, margin=0.45)
    if not got:
        return 0
    used = len(got)
    if budget - used >= 1:
        things = [ob.book(p.rng, standing=False), ob.bottle(p.rng)][: budget - used]
        used += len(p.on_surface(got[0], tbl.surfaces[0], things, align="random", inset=0.1))
    return used


def _floor_item(maker: Callable, corner: bool = False) -> Callable[[_Placer, int], int]:
    def place(p: _Placer, budget: int) -> int:
        if budget < 1:
            return 0
        spec = maker(p.rng)
        half = spec.size[0] / 2

        def at_corner(length: float) -> float:
            return half if p.rng.random() < 0.5 else length - half

        got = p.wall_group(
            [(spec, 0, _back(spec), 0.0, 0.0)], margin=0.0, s_choice=at_corner if corner else None
        )
        return len(got or [])

    return place


def _filler(p: _Placer, budget: int) -> int:
    """A small object on any free surface, or a box or bin on the floor."""
    hosts = [o for o in p.objects if o.spec.surfaces and o.support == FLOOR]
    if hosts and p.rng.random() < 0.6:
        host = hosts[int(p.rng.integers(len(hosts)))]
        surf = host.spec.surfaces[int(p.rng.integers(len(host.spec.surfaces)))]
        maker = [lambda r: ob.book(r, standing=False), ob.bottle, lambda r: ob.box(r, big=False)]
        spec = maker[int(p.rng.integers(3))](p.rng)
        return len(p.on_surface(host, surf, [spec], align="random"))
    return _floor_item([ob.box, ob.trash_can, ob.plant][int(p.rng.integers(3))])(p, budget)


_OPTIONAL: list[tuple[Callable[[_Placer, int], int], float]] = [
    (_shelf, 1.0),
    (_bed, 0.5),
    (_couch, 0.7),
    (_cabinet, 0.9),
    (_table, 0.6),
    (_shelf, 0.5),
    (_floor_item(ob.box, corner=True), 0.8),
    (_floor_item(ob.plant, corner=True), 0.6),
    (_floor_item(lambda r: ob.lamp(r, standing=True), corner=True), 0.4),
    (_wall_item(ob.picture, (1.2, 1.5)), 0.7),
    (_wall_item(ob.whiteboard, (0.9, 1.1)), 0.3),
    (_cabinet, 0.4),
]


def make_layout(preset: SyntheticPreset, rng: np.random.Generator) -> Layout:
    """Furnishes a random room of ``preset`` with instances in ``preset.instances``.

    Every room gets a door, one or two windows, a mirror, a TV and a desk with monitors (the
    reflective surfaces that leave raw-depth holes), then a random choice of furniture groups
    with stacked (monitor on desk, books on shelf boards, pillows on a bed) and touching
    (nightstand at a bed, bin at a cabinet, rows of books) objects.
    """
    size = np.array(
        [
            rng.uniform(*preset.room_width),
            rng.uniform(*preset.room_depth),
            rng.uniform(*preset.wall_height),
        ]
    )
    target = int(rng.integers(preset.instances[0], preset.instances[1] + 1))
    p = _Placer(rng, size)
    required = [
        _door,
        _wall_item(ob.window, (0.8, 1.0)),
        _wall_item(ob.mirror, (0.5, 0.9)),
        _tv,
        _desk,
    ]
    if rng.random() < 0.6:
        required.insert(2, _wall_item(ob.window, (0.8, 1.0)))
    for group in required:
        group(p, target - p.count)
    optional = [g for g, w in _OPTIONAL if rng.random() < w]
    rng.shuffle(optional)
    for group in optional:
        if p.count >= target:
            break
        group(p, target - p.count)
    for _ in range(200):
        if p.count >= target:
            break
        _filler(p, target - p.count)
    return Layout(size=size, objects=p.objects, contacts=p.contacts, reserved=p.reserved)
