"""Indoor scenes: static geometry, doors with counting lines, zones, sensors and a walking graph.

A scene is a rectangular room (walls 0.2 m thick, a ceiling) inside a larger building box: the space outside the
walls is a surrounding hallway, reached through door openings. Each door has a counting line just inside the wall,
oriented so that walking into the room crosses it from the right of ``a -> b`` to its left (``in``). People appear
and vanish at "portal" nodes in the hallway, beside each door and hidden behind the wall.

Scenes are built by name from :data:`SCENES`: ``office`` (desks, pillars, two doors), ``lobby`` (a hall with
round pillars and entrances on all four sides) and ``corridor`` (a long corridor with side doors and open ends).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Point2 = tuple[float, float]
Point3 = tuple[float, float, float]

WALL_THICKNESS_M = 0.2
_DOOR_NODE_OFFSET_M = 1.2
#: Counting lines lie across each door on the wall's inner face: a line further inside leaves people who walk along the
#: wall just inside the door within the counting hysteresis band (0.3 m), never committing to the inner side.
_LINE_INSET_M = 0.0


@dataclass(frozen=True)
class Box:
    """A solid axis-aligned box (desk, wall, cabinet). ``lo``/``hi`` are opposite corners in metres."""

    lo: Point3
    hi: Point3
    reflectivity: int = 40


@dataclass(frozen=True)
class Cylinder:
    """A solid vertical cylinder from ``z0_m`` to ``z1_m`` (round pillar)."""

    centre_xy: Point2
    radius_m: float
    z0_m: float
    z1_m: float
    reflectivity: int = 45


@dataclass(frozen=True)
class Door:
    """An opening in a wall; ``side`` is ``S``, ``N``, ``W`` or ``E``, ``offset_m`` the centre along that wall."""

    id: str
    side: str
    offset_m: float
    width_m: float


@dataclass(frozen=True)
class SensorSpec:
    """A static QT128 with its pose in the site frame (``rotation_deg`` = roll, pitch, yaw; R = Rz Ry Rx)."""

    id: str
    position_m: Point3
    rotation_deg: Point3


@dataclass(frozen=True)
class Zone:
    """A counter-clockwise polygon in the site frame with an optional occupancy limit."""

    id: str
    polygon: tuple[Point2, ...]
    limit: int | None = None


@dataclass(frozen=True)
class CountingLine:
    """A counting line ``a -> b``: right-to-left is ``in``."""

    id: str
    a: Point2
    b: Point2


@dataclass
class Scene:
    """A built scene: everything the renderer and the walkers need.

    Attributes:
        name: scene name.
        room_size_m: (width along x, depth along y) of the room interior, which spans ``[0, W] x [0, D]``.
        ceiling_m: ceiling height.
        bounds_lo, bounds_hi: the building box (inner faces of the outer walls, floor and hallway ceiling).
        boxes, cylinders: static solids, walls included.
        doors, lines, zones, sensors: as named.
        nodes: walking-graph nodes by name; ``edges`` join them (straight, obstacle-free segments).
        spots: nodes where people stop and stand.
        portals: nodes where people appear and vanish.
        exit_probability: chance that a person's next destination is a portal.
        floor_reflectivity, wall_reflectivity, ceiling_reflectivity: surface reflectivities, percent.
    """

    name: str
    room_size_m: Point2
    ceiling_m: float
    bounds_lo: Point3
    bounds_hi: Point3
    boxes: list[Box] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    doors: list[Door] = field(default_factory=list)
    lines: list[CountingLine] = field(default_factory=list)
    zones: list[Zone] = field(default_factory=list)
    sensors: list[SensorSpec] = field(default_factory=list)
    nodes: dict[str, Point2] = field(default_factory=dict)
    edges: list[tuple[str, str]] = field(default_factory=list)
    spots: list[str] = field(default_factory=list)
    portals: list[str] = field(default_factory=list)
    exit_probability: float = 0.3
    floor_reflectivity: int = 25
    wall_reflectivity: int = 55
    ceiling_reflectivity: int = 70


def _door_frame(door: Door, width: float, depth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Door centre on the wall's inner face, inward unit normal, and unit direction ``a -> b``."""
    if door.side == "S":
        c, n = (door.offset_m, 0.0), (0.0, 1.0)
    elif door.side == "N":
        c, n = (door.offset_m, depth), (0.0, -1.0)
    elif door.side == "W":
        c, n = (0.0, door.offset_m), (1.0, 0.0)
    elif door.side == "E":
        c, n = (width, door.offset_m), (-1.0, 0.0)
    else:
        raise ValueError(f"door {door.id!r}: side must be S, N, W or E, got {door.side!r}")
    centre, normal = np.asarray(c), np.asarray(n)
    # Left of u must be the inward normal: left(u) = (-u_y, u_x) = n  =>  u = (n_y, -n_x).
    along = np.array([normal[1], -normal[0]])
    return centre, normal, along


def _walls(width: float, depth: float, height: float, doors: list[Door], reflectivity: int) -> list[Box]:
    """Wall boxes around ``[0, W] x [0, D]`` with gaps for the doors (doors span the full height)."""
    t = WALL_THICKNESS_M
    boxes: list[Box] = []
    for side in ("S", "N", "W", "E"):
        length = width if side in ("S", "N") else depth
        gaps = sorted((d.offset_m - d.width_m / 2.0, d.offset_m + d.width_m / 2.0) for d in doors if d.side == side)
        start = -t
        pieces: list[tuple[float, float]] = []
        for g0, g1 in gaps:
            if g0 > start:
                pieces.append((start, g0))
            start = g1
        if start < length + t:
            pieces.append((start, length + t))
        for s0, s1 in pieces:
            if side == "S":
                boxes.append(Box((s0, -t, 0.0), (s1, 0.0, height), reflectivity))
            elif side == "N":
                boxes.append(Box((s0, depth, 0.0), (s1, depth + t, height), reflectivity))
            elif side == "W":
                boxes.append(Box((-t, s0, 0.0), (0.0, s1, height), reflectivity))
            else:
                boxes.append(Box((width, s0, 0.0), (width + t, s1, height), reflectivity))
    return boxes


def _add_doors(scene: Scene, portal_side_m: float = 3.0) -> None:
    """Counting lines, door nodes (inside, outside, portal) and their edges for every door of the scene."""
    width, depth = scene.room_size_m
    hall_m = min(-scene.bounds_lo[0], -scene.bounds_lo[1], scene.bounds_hi[0] - width, scene.bounds_hi[1] - depth)
    for door in scene.doors:
        centre, normal, along = _door_frame(door, width, depth)
        half = door.width_m / 2.0 + 0.2
        line_c = centre + normal * _LINE_INSET_M
        a, b = line_c - along * half, line_c + along * half
        scene.lines.append(CountingLine(door.id, (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
        inside = centre + normal * _DOOR_NODE_OFFSET_M
        outside = centre - normal * (WALL_THICKNESS_M + _DOOR_NODE_OFFSET_M)
        portal = centre - normal * (WALL_THICKNESS_M + hall_m / 2.0) + along * portal_side_m
        for suffix, p in (("in", inside), ("out", outside), ("portal", portal)):
            scene.nodes[f"{door.id}_{suffix}"] = (float(p[0]), float(p[1]))
        scene.edges += [(f"{door.id}_portal", f"{door.id}_out"), (f"{door.id}_out", f"{door.id}_in")]
        scene.portals.append(f"{door.id}_portal")


def _rect(x0: float, y0: float, x1: float, y1: float) -> tuple[Point2, ...]:
    """Counter-clockwise rectangle."""
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def _grid_edges(names: list[str]) -> list[tuple[str, str]]:
    return [(names[i], names[i + 1]) for i in range(len(names) - 1)]


def build_office() -> Scene:
    """A 24 x 14 m office floor: four desk islands, two south desks, two pillars, two doors on the south wall."""
    w, d, h = 24.0, 14.0, 3.0
    scene = Scene(
        name="office",
        room_size_m=(w, d),
        ceiling_m=h,
        bounds_lo=(-4.0, -4.0, 0.0),
        bounds_hi=(w + 4.0, d + 4.0, h),
        doors=[Door("door_west", "S", 5.0, 1.6), Door("door_east", "S", 19.0, 1.6)],
        exit_probability=0.25,
    )
    scene.boxes = _walls(w, d, h, scene.doors, scene.wall_reflectivity)
    # Desk islands (2 x 2 desks, 0.75 m high) north of the main aisle, two islands south of it.
    for cx in (4.0, 9.0, 15.0, 20.0):
        scene.boxes.append(Box((cx - 1.6, 9.7, 0.0), (cx + 1.6, 11.3, 0.75), 35))
        # Low partition screens along the islands' middle.
        scene.boxes.append(Box((cx - 1.6, 10.47, 0.75), (cx + 1.6, 10.53, 1.25), 60))
    for cx in (9.0, 15.0):
        scene.boxes.append(Box((cx - 1.6, 2.4, 0.0), (cx + 1.6, 4.0, 0.75), 35))
    # Cabinets along the north wall and two square pillars.
    scene.boxes.append(Box((10.8, 13.4, 0.0), (13.2, 14.0, 1.9), 40))
    for px, py in ((12.0, 4.0), (12.0, 10.5)):
        scene.boxes.append(Box((px - 0.3, py - 0.3, 0.0), (px + 0.3, py + 0.3, h), 45))
    # Sensors on the ceiling, 2.7 m up, tilted 10 deg towards each other.
    scene.sensors = [
        SensorSpec("qt_west", (6.0, 7.0, 2.7), (0.0, 10.0, 0.0)),
        SensorSpec("qt_east", (18.0, 7.0, 2.7), (0.0, 10.0, 180.0)),
    ]
    aisle_x = [1.3, 4.0, 5.0, 6.5, 9.0, 12.0, 15.0, 17.5, 19.0, 20.0, 22.7]
    aisle = [f"aisle_{i}" for i in range(len(aisle_x))]
    for name, x in zip(aisle, aisle_x, strict=True):
        scene.nodes[name] = (x, 7.0)
    scene.edges += _grid_edges(aisle)
    south = ["south_0", "south_1", "south_2", "south_3", "south_4"]
    for name, x in zip(south, [5.0, 9.0, 12.0, 15.0, 19.0], strict=True):
        scene.nodes[name] = (x, 1.2)
    scene.edges += _grid_edges(south)
    spots: dict[str, Point2] = {
        "desk_a": (4.0, 8.9),
        "desk_b": (9.0, 8.9),
        "desk_c": (15.0, 8.9),
        "desk_d": (20.0, 8.9),
        "south_desk_b": (9.0, 5.0),
        "south_desk_c": (15.0, 5.0),
        "west_n": (1.3, 11.0),
        "west_s": (1.3, 3.0),
        "east_n": (22.7, 11.0),
        "east_s": (22.7, 3.0),
        "north_a": (4.0, 12.4),
        "north_b": (9.0, 12.4),
        "north_c": (15.0, 12.4),
        "north_d": (20.0, 12.4),
        "printer": (12.0, 2.2),
    }
    scene.nodes.update(spots)
    scene.nodes["gap_w"] = (6.5, 12.4)
    scene.nodes["gap_e"] = (17.5, 12.4)
    scene.edges += [
        ("desk_a", "aisle_1"),
        ("desk_b", "aisle_4"),
        ("desk_c", "aisle_6"),
        ("desk_d", "aisle_9"),
        ("south_desk_b", "aisle_4"),
        ("south_desk_c", "aisle_6"),
        ("west_n", "aisle_0"),
        ("west_s", "aisle_0"),
        ("east_n", "aisle_10"),
        ("east_s", "aisle_10"),
        ("gap_w", "aisle_3"),
        ("gap_e", "aisle_7"),
        ("north_a", "gap_w"),
        ("north_b", "gap_w"),
        ("north_c", "gap_e"),
        ("north_d", "gap_e"),
        ("printer", "south_2"),
        ("south_0", "aisle_2"),
        ("south_4", "aisle_8"),
        ("door_west_in", "south_0"),
        ("door_east_in", "south_4"),
    ]
    scene.spots = list(spots)
    _add_doors(scene)
    scene.zones = [
        Zone("room", _rect(0.0, 0.0, w, d), limit=40),
        Zone("desks", _rect(1.0, 8.3, 23.0, 13.8), limit=16),
        Zone("entrance_west", _rect(3.0, 0.0, 7.0, 2.5)),
        Zone("entrance_east", _rect(17.0, 0.0, 21.0, 2.5)),
    ]
    return scene


def build_lobby() -> Scene:
    """A 30 x 24 m hall, 4.5 m high, with round pillars, a reception desk and entrances on all four sides."""
    w, d, h = 30.0, 24.0, 4.5
    scene = Scene(
        name="lobby",
        room_size_m=(w, d),
        ceiling_m=h,
        bounds_lo=(-5.0, -5.0, 0.0),
        bounds_hi=(w + 5.0, d + 5.0, h),
        doors=[
            Door("south_main", "S", 15.0, 3.0),
            Door("south_side", "S", 5.0, 1.8),
            Door("north", "N", 15.0, 2.4),
            Door("west", "W", 12.0, 2.0),
            Door("east", "E", 12.0, 2.0),
        ],
        exit_probability=0.55,
        floor_reflectivity=35,
    )
    scene.boxes = _walls(w, d, h, scene.doors, scene.wall_reflectivity)
    for px in (7.5, 22.5):
        for py in (7.5, 16.5):
            scene.cylinders.append(Cylinder((px, py), 0.4, 0.0, h, 50))
    scene.boxes.append(Box((12.0, 19.0, 0.0), (18.0, 19.8, 1.1), 30))  # reception desk
    scene.boxes.append(Box((3.0, 22.3, 0.0), (6.0, 22.8, 0.45), 30))  # bench
    scene.boxes.append(Box((24.0, 1.0, 0.0), (27.0, 1.5, 0.45), 30))  # bench
    scene.sensors = [
        SensorSpec("qt_sw", (9.0, 9.0, 3.6), (0.0, 8.0, 45.0)),
        SensorSpec("qt_ne", (21.0, 15.0, 3.6), (0.0, 8.0, -135.0)),
        SensorSpec("qt_n", (15.0, 21.5, 3.6), (0.0, 12.0, -90.0)),
    ]
    # A walking grid with 3 m spacing, avoiding the pillars (they sit between grid lines).
    xs = [3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 24.0, 27.0]
    ys = [3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0]
    names: dict[tuple[int, int], str] = {}
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            if 11.0 <= x <= 19.0 and 18.5 <= y <= 20.5:
                continue  # the reception desk
            name = f"g_{i}_{j}"
            names[(i, j)] = name
            scene.nodes[name] = (x, y)
    for (i, j), name in names.items():
        for di, dj in ((1, 0), (0, 1)):
            other = names.get((i + di, j + dj))
            if other is not None and not segment_blocked(scene, scene.nodes[name], scene.nodes[other]):
                scene.edges.append((name, other))
    # Spots: waiting in front of the reception, by the benches, near the pillars.
    spots = {
        "reception_1": (13.5, 16.5),
        "reception_2": (16.5, 16.5),
        "bench_w": (4.5, 21.7),
        "bench_e": (25.5, 2.1),
        "meet_1": (10.5, 13.5),
        "meet_2": (19.5, 10.5),
        "meet_3": (7.5, 13.5),
        "meet_4": (22.5, 13.5),
    }
    scene.nodes.update(spots)
    scene.edges += [
        ("reception_1", "g_4_4"),
        ("reception_2", "g_5_4"),
        ("bench_w", "g_0_6"),
        ("bench_e", "g_7_0"),
        ("meet_1", "g_3_4"),
        ("meet_2", "g_6_3"),
        ("meet_3", "g_2_4"),
        ("meet_4", "g_7_4"),
    ]
    scene.spots = list(spots)
    _add_doors(scene)
    scene.edges += [
        ("south_main_in", "g_4_0"),
        ("south_side_in", "g_1_0"),
        ("north_in", "g_4_6"),
        ("west_in", "g_0_3"),
        ("east_in", "g_8_3"),
    ]
    scene.zones = [
        Zone("hall", _rect(0.0, 0.0, w, d), limit=80),
        Zone("reception", _rect(10.0, 15.5, 20.0, 19.0), limit=10),
        Zone("south_entrance", _rect(11.0, 0.0, 19.0, 4.0)),
    ]
    return scene


def build_corridor() -> Scene:
    """A 40 x 3 m corridor, 2.8 m high, open at both ends, with two side doors to offices."""
    w, d, h = 40.0, 3.0, 2.8
    scene = Scene(
        name="corridor",
        room_size_m=(w, d),
        ceiling_m=h,
        bounds_lo=(-4.0, -3.0, 0.0),
        bounds_hi=(w + 4.0, d + 3.0, h),
        doors=[
            Door("end_west", "W", 1.5, 2.6),
            Door("end_east", "E", 1.5, 2.6),
            Door("office_a", "N", 12.0, 1.2),
            Door("office_b", "S", 28.0, 1.2),
        ],
        exit_probability=0.6,
    )
    scene.boxes = _walls(w, d, h, scene.doors, scene.wall_reflectivity)
    scene.boxes.append(Box((19.0, 2.55, 0.0), (21.0, 3.0, 1.2), 40))  # lockers
    scene.sensors = [
        SensorSpec("qt_a", (10.0, 1.5, 2.6), (0.0, 5.0, 0.0)),
        SensorSpec("qt_b", (30.0, 1.5, 2.6), (0.0, 5.0, 180.0)),
    ]
    xs = [1.5, 6.0, 12.0, 16.0, 20.0, 24.0, 28.0, 34.0, 38.5]
    lane = [f"lane_{i}" for i in range(len(xs))]
    for name, x in zip(lane, xs, strict=True):
        scene.nodes[name] = (x, 1.5)
    scene.edges += _grid_edges(lane)
    spots = {"notice": (6.0, 2.4), "locker": (20.0, 2.0), "window": (34.0, 0.6)}
    scene.nodes.update(spots)
    scene.edges += [("notice", "lane_1"), ("locker", "lane_4"), ("window", "lane_7")]
    scene.spots = list(spots)
    _add_doors(scene)
    scene.edges += [
        ("end_west_in", "lane_1"),
        ("end_east_in", "lane_7"),
        ("office_a_in", "lane_2"),
        ("office_b_in", "lane_6"),
    ]
    scene.zones = [
        Zone("corridor", _rect(0.0, 0.0, w, d), limit=30),
        Zone("middle", _rect(15.0, 0.0, 25.0, d)),
    ]
    return scene


def segment_blocked(scene: Scene, a: Point2, b: Point2, clearance_m: float = 0.25) -> bool:
    """True when the segment ``a -> b`` passes within ``clearance_m`` of a solid (walls included)."""
    pa, pb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(2, int(np.linalg.norm(pb - pa) / 0.05) + 2)
    pts = pa + (pb - pa) * np.linspace(0.0, 1.0, n)[:, None]
    for box in scene.boxes:
        if box.hi[2] < 0.2:
            continue
        lo = np.asarray(box.lo[:2]) - clearance_m
        hi = np.asarray(box.hi[:2]) + clearance_m
        if np.any(np.all((pts > lo) & (pts < hi), axis=1)):
            return True
    for cyl in scene.cylinders:
        if np.any(np.linalg.norm(pts - np.asarray(cyl.centre_xy), axis=1) < cyl.radius_m + clearance_m):
            return True
    return False


def check_scene(scene: Scene) -> None:
    """Validate a scene: edges name known nodes, are free of obstacles, and join one connected graph.

    Raises:
        ValueError: naming the first problem found.
    """
    for a, b in scene.edges:
        for name in (a, b):
            if name not in scene.nodes:
                raise ValueError(f"scene {scene.name}: edge ({a}, {b}) names unknown node {name!r}")
        if segment_blocked(scene, scene.nodes[a], scene.nodes[b]):
            raise ValueError(f"scene {scene.name}: edge ({a}, {b}) runs through an obstacle")
    seen = {next(iter(scene.nodes))}
    frontier = list(seen)
    adjacency: dict[str, set[str]] = {n: set() for n in scene.nodes}
    for a, b in scene.edges:
        adjacency[a].add(b)
        adjacency[b].add(a)
    while frontier:
        node = frontier.pop()
        for other in adjacency[node] - seen:
            seen.add(other)
            frontier.append(other)
    missing = sorted(set(scene.nodes) - seen)
    if missing:
        raise ValueError(f"scene {scene.name}: nodes not connected to the rest: {missing}")
    for name in (*scene.spots, *scene.portals):
        if name not in scene.nodes:
            raise ValueError(f"scene {scene.name}: spot or portal {name!r} is not a node")


SCENES: dict[str, Callable[[], Scene]] = {
    "office": build_office,
    "lobby": build_lobby,
    "corridor": build_corridor,
}


def build_scene(name: str) -> Scene:
    """Build a scene by name; ``ValueError`` listing the valid names otherwise."""
    try:
        builder = SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; valid: {sorted(SCENES)}") from None
    scene = builder()
    check_scene(scene)
    return scene
