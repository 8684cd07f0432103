"""Procedural indoor scenes: layout, looks, obstacles, and their occupancy grid.

A scene is made from one integer seed (:func:`generate_scene`), in three layers:

1. **Layout** on a grid of 0.5 m tiles. Rooms sit in a grid of slots (``rows x cols``); a random
   spanning tree of the slots, plus a few extra edges that close loops, says which rooms a
   corridor joins. A corridor leaves one room, turns into the gap between the rooms and turns
   again into the other room (a Z; straight where the doors line up). Narrow corridors (1.0 m)
   give tight 90 degree turns; a corner may instead be cut by a 45 degree wall (a chamfer),
   which makes a soft turn. Every non-free tile that touches a free one becomes wall.
2. **Looks.** Each room and corridor has its own floor and wall pattern and colours (checker,
   tiles, planks, bricks, stripes, smooth noise), and rooms carry posters, so places can be told
   apart: the topological map relies on recognising them.
3. **Obstacles** in the rooms. Easy: boxes and sofas. Hard, as in the paper's test scenarios:
   tables and chairs whose thin legs are all the robot can hit (the tops are above it),
   low-contrast objects coloured like the floor or the walls, and glass panels (alpha 0.15)
   that are nearly invisible but solid. An obstacle is kept only if it leaves every corridor
   reachable for the robot (checked on the inflated occupancy grid) and most of its room too.

A scene is plain data (:class:`Part` geoms, :class:`Material` looks, :class:`Region` floors);
:mod:`flownav_minimal.sim.world` turns it into a MuJoCo model. The same seed and arguments always
give the same scene, so a scene is stored as its seed.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# ---- the robot's footprint, as far as scenes need it --------------------------------------------
ROBOT_RADIUS = 0.17  # m; the TurtleBot 4 is 0.34 m across
ROBOT_BOTTOM, ROBOT_TOP = 0.02, 0.36  # m; the collision cylinder's height range

# ---- scene layout ------------------------------------------------------------------------------
TILE = 0.5  # m, the layout grid
SLOT = 12  # tiles per room slot (6 m); rooms are 5-8 tiles with at least 2 tiles of margin
WALL_HEIGHT = 2.2  # m, also the ceiling height
GRID_RESOLUTION = 0.1  # m, default occupancy grid cell
PLAN_CLEARANCE = 0.25  # m, robot radius + a safety margin: the inflation used to check layouts

GLASS_RGBA = (0.75, 0.9, 0.95, 0.15)  # nearly invisible


# ================================================================================================
# Scene description
# ================================================================================================


@dataclass(frozen=True)
class Part:
    """One MuJoCo geom: a box or an upright cylinder.

    ``size`` is (half x, half y, half z) for a box (in its own frame, turned by ``yaw``) and
    (radius, half height) for a cylinder. Parts with ``collides`` stop the robot (if they reach
    into its height range ``ROBOT_BOTTOM .. ROBOT_TOP``); the others are looks only.
    """

    shape: str  # "box" or "cylinder"
    pos: tuple[float, float, float]  # centre, metres
    size: tuple[float, ...]
    category: str  # wall, chamfer, floor, ceiling, poster, box, sofa, table, chair, low_contrast, glass
    yaw: float = 0.0  # radians about +z
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    material: str | None = None  # overrides rgba where set
    collides: bool = True

    def z_range(self) -> tuple[float, float]:
        half = self.size[2] if self.shape == "box" else self.size[1]
        return self.pos[2] - half, self.pos[2] + half

    def blocks_robot(self) -> bool:
        """True if the robot's cylinder can touch it (it collides and overlaps the robot height)."""
        lo, hi = self.z_range()
        return self.collides and lo < ROBOT_TOP and hi > ROBOT_BOTTOM


TEXTURE_PX = 64  # texels per side of one material's texture

PATTERNS = ("flat", "checker", "tiles", "planks", "bricks", "stripes", "noise", "blobs")


@dataclass(frozen=True)
class Material:
    """A surface look: a periodic pattern in two colours, drawn by :meth:`texture`.

    Floors and walls repeat the pattern every ``period`` metres (aligned to the scene frame, so
    neighbouring faces match); posters stretch it once over their face.
    """

    name: str
    pattern: str  # one of PATTERNS
    rgb1: tuple[float, float, float]  # base colour, 0..1
    rgb2: tuple[float, float, float]  # second colour (lines, mortar, checks, marks)
    period: float = 1.0  # metres per repeat of the pattern
    seed: int = 0  # for the random parts of the pattern

    def texture(self, size: int = TEXTURE_PX) -> np.ndarray:
        """(size, size, 3) uint8 RGB; seamless when tiled (except "blobs", used on posters).

        Row 0 is v = 0, which the mesh maps to the bottom of a wall face.
        """
        rng = np.random.default_rng(self.seed)
        v, u = (np.mgrid[0:size, 0:size] + 0.5) / size  # texel centres in [0, 1)
        c1, c2 = np.array(self.rgb1), np.array(self.rgb2)
        n = int(rng.integers(2, 5))
        if self.pattern == "flat":
            mix = np.zeros_like(u)
        elif self.pattern == "checker":
            mix = (np.floor(u * 2) + np.floor(v * 2)) % 2
        elif self.pattern == "tiles":  # grout lines around n x n tiles
            mix = (((u * n) % 1 < 0.08) | ((v * n) % 1 < 0.08)).astype(float)
        elif self.pattern == "planks":  # n boards along u, seams offset per board
            board = np.floor(v * n)
            offsets = rng.random(n)
            mix = (((v * n) % 1 < 0.1) | (((u + offsets[board.astype(int)]) % 1) < 0.04)).astype(float)
            mix = np.maximum(mix, 0.25 * (board % 2))
        elif self.pattern == "bricks":
            row = np.floor(v * 2 * n)
            shifted = (u * n + 0.5 * (row % 2)) % 1
            mix = (((v * 2 * n) % 1 < 0.12) | (shifted < 0.06)).astype(float)
        elif self.pattern == "stripes":  # horizontal bands of random widths
            mix = (np.sin(2 * np.pi * n * v + rng.uniform(0, 2 * np.pi)) > rng.uniform(-0.5, 0.5))
            mix = mix.astype(float)
        elif self.pattern == "noise":  # smooth periodic noise: integer-frequency waves
            mix = np.zeros_like(u)
            for _ in range(6):
                fu, fv = rng.integers(1, 4, size=2)
                mix += np.sin(2 * np.pi * (fu * u + fv * v) + rng.uniform(0, 2 * np.pi))
            mix = np.clip(0.5 + mix / 6, 0, 1)
        elif self.pattern == "blobs":  # a few discs and bars in bright colours, on c1
            img = np.broadcast_to(c1, (size, size, 3)).copy()
            for _ in range(int(rng.integers(2, 6))):
                colour = np.array(_hsv(rng.random(), rng.uniform(0.6, 1), rng.uniform(0.5, 1)))
                cu, cv, r = rng.random(), rng.random(), rng.uniform(0.1, 0.3)
                if rng.random() < 0.5:
                    inside = (u - cu) ** 2 + (v - cv) ** 2 < r ** 2
                else:
                    inside = (abs(u - cu) < r) & (abs(v - cv) < r / 3)
                img[inside] = colour
            return np.round(img * 255).astype(np.uint8)
        else:
            raise ValueError(f"unknown pattern {self.pattern!r} (known: {PATTERNS})")
        img = (1 - mix)[..., None] * c1 + mix[..., None] * c2
        return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


@dataclass(frozen=True)
class Region:
    """A room or a corridor: its floor rectangles (metres) and its looks."""

    name: str  # "room0", "corridor3"
    kind: str  # "room" or "corridor"
    rects: tuple[tuple[float, float, float, float], ...]  # (x0, y0, x1, y1)
    floor: Material
    wall: Material


@dataclass
class Scene:
    """Everything needed to build, render and plan in one generated scene.

    Attributes:
        seed: the seed it was generated from (``generate_scene(seed, rows, cols)`` rebuilds it).
        rows, cols: the room slots.
        size: (width, height) metres; the scene spans [0, width] x [0, height].
        regions: rooms and corridors.
        parts: every geom except the robot.
        doors: (x, y) points where a corridor enters a room.
        waypoints: points on the corridor centre lines, all mutually reachable.
        obstacle_counts: category -> number of obstacles placed.
        poster_materials: the posters' own materials.
    """

    seed: int
    rows: int
    cols: int
    size: tuple[float, float]
    regions: list[Region]
    parts: list[Part]
    doors: list[tuple[float, float]]
    waypoints: list[tuple[float, float]]
    obstacle_counts: dict[str, int] = field(default_factory=dict)
    poster_materials: list[Material] = field(default_factory=list)

    def materials(self) -> list[Material]:
        """Every material the parts use, each once."""
        seen: dict[str, Material] = {}
        for region in self.regions:
            seen.setdefault(region.floor.name, region.floor)
            seen.setdefault(region.wall.name, region.wall)
        for m in self.poster_materials:
            seen.setdefault(m.name, m)
        return list(seen.values())

    def summary(self) -> dict:
        """Seed, size and counts, for a scenes.json."""
        return {
            "seed": self.seed,
            "rows": self.rows,
            "cols": self.cols,
            "size_m": [round(self.size[0], 2), round(self.size[1], 2)],
            "rooms": sum(r.kind == "room" for r in self.regions),
            "corridors": sum(r.kind == "corridor" for r in self.regions),
            "obstacles": dict(self.obstacle_counts),
            "geoms": len(self.parts),
        }


# ================================================================================================
# Occupancy grid
# ================================================================================================


class OccupancyGrid:
    """A 2D grid of the scene's obstacles at the robot's height.

    Cell (i, j) covers x in origin_x + [j, j + 1) res and y in origin_y + [i, i + 1) res: rows
    run along +y (this is *not* image order; :meth:`World.top_down_map` flips it for display).
    A cell is occupied where its centre lies in a part's footprint; a part thinner than a cell
    (a glass panel, a table leg) still occupies the cells it crosses. Cells outside every floor
    are occupied too. Clearances are therefore accurate to about half a cell.

    Attributes:
        occupied: (H, W) bool.
        resolution: metres per cell.
        origin: (x, y) of the grid's lower-left corner.
    """

    def __init__(self, occupied: np.ndarray, resolution: float, origin: tuple[float, float]):
        self.occupied = occupied
        self.resolution = float(resolution)
        self.origin = (float(origin[0]), float(origin[1]))
        self._clearance: np.ndarray | None = None
        self._clearance_rows: list[list[float]] | None = None
        self._components: dict[float, np.ndarray] = {}

    @classmethod
    def from_parts(cls, parts: list[Part], size: tuple[float, float],
                   resolution: float = GRID_RESOLUTION) -> OccupancyGrid:
        """Rasterise every part that blocks the robot (see :meth:`Part.blocks_robot`); cells
        that no floor part covers (outside the rooms and corridors) are occupied too."""
        w = int(math.ceil(size[0] / resolution))
        h = int(math.ceil(size[1] / resolution))
        mask = np.ones((h, w), np.uint8)
        for part in parts:
            if part.category == "floor":
                rasterize_part(mask, part, resolution, value=0)
        for part in parts:
            if part.blocks_robot():
                rasterize_part(mask, part, resolution)
        return cls(mask.astype(bool), resolution, (0.0, 0.0))

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    def clearance(self) -> np.ndarray:
        """(H, W) float32 metres from each cell centre to the nearest occupied cell's edge."""
        if self._clearance is None:
            free = (~self.occupied).astype(np.uint8)
            d = cv2.distanceTransform(free, cv2.DIST_L2, 5)  # pixels, centre to centre
            self._clearance = np.maximum(d - 0.5, 0.0) * self.resolution
        return self._clearance

    def free(self, radius: float) -> np.ndarray:
        """(H, W) bool: cells where a disc of ``radius`` around the centre touches nothing."""
        return self.clearance() >= radius

    def reachable(self, radius: float) -> np.ndarray:
        """(H, W) bool: the largest connected part of :meth:`free` (8-connected)."""
        key = round(radius, 6)
        if key not in self._components:
            free = self.free(radius).astype(np.uint8)
            n, labels = cv2.connectedComponents(free, connectivity=8)
            if n <= 1:
                self._components[key] = np.zeros_like(free, dtype=bool)
            else:
                counts = np.bincount(labels.ravel())
                counts[0] = 0
                self._components[key] = labels == int(np.argmax(counts))
        return self._components[key]

    def to_cell(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell holding (x, y), clipped to the grid."""
        h, w = self.occupied.shape
        j = int(np.clip((x - self.origin[0]) / self.resolution, 0, w - 1))
        i = int(np.clip((y - self.origin[1]) / self.resolution, 0, h - 1))
        return i, j

    def to_world(self, i: float, j: float) -> tuple[float, float]:
        """Centre (x, y) of cell (i, j)."""
        return (self.origin[0] + (j + 0.5) * self.resolution,
                self.origin[1] + (i + 0.5) * self.resolution)

    def clearance_at(self, x: float, y: float) -> float:
        """Clearance at a point, interpolated bilinearly between cell centres."""
        if self._clearance_rows is None:  # Python lists: far faster than numpy for one point
            self._clearance_rows = self.clearance().tolist()
        clear = self._clearance_rows
        h, w = self.occupied.shape
        fx = min(max((x - self.origin[0]) / self.resolution - 0.5, 0.0), w - 1.0)
        fy = min(max((y - self.origin[1]) / self.resolution - 0.5, 0.0), h - 1.0)
        j, i = min(int(fx), w - 2), min(int(fy), h - 2)
        tx, ty = fx - j, fy - i
        top = clear[i][j] * (1 - tx) + clear[i][j + 1] * tx
        bottom = clear[i + 1][j] * (1 - tx) + clear[i + 1][j + 1] * tx
        return top * (1 - ty) + bottom * ty

    def obstacle_direction(self, x: float, y: float, step: float = 0.02) -> float:
        """Heading (radians) from a point towards its nearest obstacle: down the clearance
        field's gradient, by central differences `step` apart."""
        gx = self.clearance_at(x + step, y) - self.clearance_at(x - step, y)
        gy = self.clearance_at(x, y + step) - self.clearance_at(x, y - step)
        return math.atan2(-gy, -gx)

    def clearance_at_points(self, points: np.ndarray) -> np.ndarray:
        """(N,) clearance at (N, 2) points, interpolated bilinearly between cell centres."""
        clear = self.clearance()
        h, w = clear.shape
        fx = np.minimum(np.maximum((points[:, 0] - self.origin[0]) / self.resolution - 0.5, 0.0), w - 1)
        fy = np.minimum(np.maximum((points[:, 1] - self.origin[1]) / self.resolution - 0.5, 0.0), h - 1)
        j0, i0 = np.minimum(fx.astype(int), w - 2), np.minimum(fy.astype(int), h - 2)
        tx, ty = fx - j0, fy - i0
        top = clear[i0, j0] * (1 - tx) + clear[i0, j0 + 1] * tx
        bottom = clear[i0 + 1, j0] * (1 - tx) + clear[i0 + 1, j0 + 1] * tx
        return top * (1 - ty) + bottom * ty

    def free_ahead(self, position: np.ndarray, yaw: np.ndarray, radius: float, limit: float = 1.0,
                   step: float = 0.01) -> np.ndarray:
        """(N,) metres a disc of `radius` at each (N, 2) position can drive straight along its
        (N,) heading before it touches an obstacle (where the clearance falls below `radius`),
        in `step`s, at most `limit`: the range a bumper-height sensor would read dead ahead."""
        d = np.arange(0.0, limit + step / 2, step)  # (D,)
        heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # (N, 2)
        points = position[:, None] + d[None, :, None] * heading[:, None]  # (N, D, 2)
        blocked = self.clearance_at_points(points.reshape(-1, 2)).reshape(len(position), len(d)) < radius
        return np.where(blocked.any(axis=1), d[blocked.argmax(axis=1)], limit)

    def sample_point(self, rng: np.random.Generator, radius: float,
                     mask: np.ndarray | None = None) -> tuple[float, float]:
        """A random cell centre with clearance >= radius in the reachable area (and ``mask``)."""
        ok = self.reachable(radius) if mask is None else self.reachable(radius) & mask
        cells = np.flatnonzero(ok)
        if len(cells) == 0:
            raise ValueError(f"no reachable cell with clearance {radius} m")
        i, j = np.unravel_index(int(cells[rng.integers(len(cells))]), ok.shape)
        return self.to_world(i, j)


def footprint(part: Part) -> np.ndarray:
    """(4, 2) corners of a box part's footprint, metres."""
    hx, hy = part.size[0], part.size[1]
    c, s = math.cos(part.yaw), math.sin(part.yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.array(part.pos[:2])


def rasterize_part(mask: np.ndarray, part: Part, resolution: float, value: int = 1) -> None:
    """Set ``mask`` (rows along +y) to ``value`` at the cells whose centres the part's footprint
    covers.

    A part thinner than a cell (a glass panel, a table leg) is widened to half a cell (a leg to
    a radius of res / sqrt 2), so it still marks the cells it crosses: nothing solid is ever
    missing from the grid.
    """
    res = resolution
    x, y = part.pos[:2]
    if part.shape == "box":
        hx, hy = max(part.size[0], res / 2), max(part.size[1], res / 2)
        reach = math.hypot(hx, hy)
    else:
        radius = max(part.size[0], res / math.sqrt(2.0))
        reach = radius
    h, w = mask.shape
    j0, j1 = max(int(math.floor((x - reach) / res)), 0), min(int(math.ceil((x + reach) / res)) + 1, w)
    i0, i1 = max(int(math.floor((y - reach) / res)), 0), min(int(math.ceil((y + reach) / res)) + 1, h)
    if j0 >= j1 or i0 >= i1:
        return
    dx = (np.arange(j0, j1) + 0.5) * res - x  # (nj,)
    dy = (np.arange(i0, i1) + 0.5) * res - y  # (ni,)
    dx, dy = dx[None, :], dy[:, None]
    if part.shape == "box":
        c, s = math.cos(part.yaw), math.sin(part.yaw)
        inside = (np.abs(c * dx + s * dy) <= hx + 1e-9) & (np.abs(-s * dx + c * dy) <= hy + 1e-9)
    else:
        inside = dx ** 2 + dy ** 2 <= radius ** 2 + 1e-12
    mask[i0:i1, j0:j1][inside] = value


# ================================================================================================
# Scene generation
# ================================================================================================


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return tuple(round(c, 3) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))  # type: ignore[return-value]


def _region_looks(rng: np.random.Generator, name: str, kind: str) -> tuple[Material, Material]:
    """A floor and a wall material, each with its own hue and pattern."""
    fh, wh = rng.random(), rng.random()
    floor = Material(
        name=f"floor_{name}",
        pattern=str(rng.choice(["checker", "tiles", "planks", "noise", "flat"])),
        rgb1=_hsv(fh, rng.uniform(0.15, 0.6), rng.uniform(0.3, 0.75)),
        rgb2=_hsv(fh + rng.uniform(-0.15, 0.15), rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.9)),
        period=float(rng.choice([0.5, 1.0, 2.0])),
        seed=int(rng.integers(2**31)),
    )
    wall = Material(
        name=f"wall_{name}",
        pattern=str(rng.choice(["flat", "bricks", "stripes", "tiles", "noise"] if kind == "room"
                               else ["flat", "stripes", "noise"])),
        rgb1=_hsv(wh, rng.uniform(0.1, 0.55), rng.uniform(0.5, 0.95)),
        rgb2=_hsv(wh + rng.uniform(-0.2, 0.2), rng.uniform(0.1, 0.6), rng.uniform(0.3, 0.9)),
        period=float(rng.choice([1.0, 2.2])),
        seed=int(rng.integers(2**31)),
    )
    return floor, wall


@dataclass
class _Room:
    x0: int
    y0: int
    x1: int
    y1: int  # tiles, x1 / y1 exclusive


def _spanning_edges(rng: np.random.Generator, rows: int, cols: int,
                    extra: float) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """A random spanning tree of the rows x cols slot grid (Kruskal on shuffled edges), plus each
    remaining edge with probability ``extra`` (loops give more than one way between rooms)."""
    edges = [((r, c), (r, c + 1)) for r in range(rows) for c in range(cols - 1)]
    edges += [((r, c), (r + 1, c)) for r in range(rows - 1) for c in range(cols)]
    order = rng.permutation(len(edges))
    parent = {(r, c): (r, c) for r in range(rows) for c in range(cols)}

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a

    chosen, rest = [], []
    for k in order:
        a, b = edges[k]
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append(edges[k])
        else:
            rest.append(edges[k])
    chosen += [e for e in rest if rng.random() < extra]
    return chosen


def _corridor(rng: np.random.Generator, a: _Room, b: _Room, width: int):
    """Tile rectangles, corner points and door points of a corridor from room a to room b, b
    lying to the +x side of a. Returns (rects, corners, doors); rects are (x0, y0, x1, y1) tiles,
    corners are (outer corner point, the corridor's corner block) pairs for chamfers."""
    lo = max(a.y0, b.y0)
    hi = min(a.y1, b.y1) - width
    if lo <= hi and rng.random() < 0.3:  # the doors line up: a straight corridor
        ya = yb = int(rng.integers(lo, hi + 1))
    else:
        ya = int(rng.integers(a.y0, a.y1 - width + 1))
        yb = int(rng.integers(b.y0, b.y1 - width + 1))
    xm = int(rng.integers(a.x1, b.x0 - width + 1))  # the leg across the gap: columns xm .. xm+W
    doors = [(a.x1, ya + width / 2), (b.x0, yb + width / 2)]
    if ya == yb:
        return [(a.x1, ya, b.x0, ya + width)], [], doors
    rects = [
        (a.x1, ya, xm + width, ya + width),
        (xm, min(ya, yb), xm + width, max(ya, yb) + width),
        (xm, yb, b.x0, yb + width),
    ]
    up = yb > ya
    corners = [  # the outer corner of each turn, where a chamfer softens it
        ((xm + width, ya) if up else (xm + width, ya + width), (xm, ya, xm + width, ya + width)),
        ((xm, yb + width) if up else (xm, yb), (xm, yb, xm + width, yb + width)),
    ]
    return rects, corners, doors


def _swap_room(r: _Room) -> _Room:
    return _Room(r.y0, r.x0, r.y1, r.x1)


def _layout(rng: np.random.Generator, rows: int, cols: int):
    """Rooms and corridors on the tile grid: (free (H, W) bool, region id (H, W) int,
    rooms, corridors [(rects, corners, doors)])."""
    rooms: list[_Room] = []
    for r in range(rows):
        for c in range(cols):
            w, h = int(rng.integers(5, 9)), int(rng.integers(5, 9))
            x0 = c * SLOT + int(rng.integers(2, SLOT - 2 - w + 1))
            y0 = r * SLOT + int(rng.integers(2, SLOT - 2 - h + 1))
            rooms.append(_Room(x0, y0, x0 + w, y0 + h))
    corridors = []
    for (ra, ca), (rb, cb) in _spanning_edges(rng, rows, cols, extra=0.25):
        a, b = rooms[ra * cols + ca], rooms[rb * cols + cb]
        width = int(rng.choice([2, 3]))  # 1.0 m (tight) or 1.5 m
        if ra == rb:  # side by side
            rects, corners, doors = _corridor(rng, a, b, width)
        else:  # one above the other: build it with x and y swapped, then swap back
            rects, corners, doors = _corridor(rng, _swap_room(a), _swap_room(b), width)
            rects = [(y0, x0, y1, x1) for x0, y0, x1, y1 in rects]
            corners = [((p[1], p[0]), (q[1], q[0], q[3], q[2])) for p, q in corners]
            doors = [(d[1], d[0]) for d in doors]
        corridors.append((rects, corners, doors))
    shape = (rows * SLOT, cols * SLOT)
    free = np.zeros(shape, bool)
    region = np.full(shape, -1, int)
    for k, room in enumerate(rooms):
        free[room.y0:room.y1, room.x0:room.x1] = True
        region[room.y0:room.y1, room.x0:room.x1] = k
    for k, (rects, _, _) in enumerate(corridors):
        for x0, y0, x1, y1 in rects:
            block = region[y0:y1, x0:x1]
            block[block < 0] = len(rooms) + k  # rooms keep their own tiles
            free[y0:y1, x0:x1] = True
    return free, region, rooms, corridors


def _wall_boxes(free: np.ndarray, region: np.ndarray) -> list[tuple[int, int, int, int, int]]:
    """Merge the wall tiles (non-free tiles next to a free one, 8-neighbourhood) into rectangles
    (x0, y0, x1, y1, region whose wall material they get), greedily: row runs, then stacked."""
    padded = np.pad(free, 1)
    near = np.zeros_like(free)
    h, w = free.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    wall = near & ~free
    # the material of a wall tile: a 4-neighbour's region, else a diagonal one's
    owner = np.full(free.shape, -1, int)
    preg = np.pad(region, 1, constant_values=-1)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        cand = preg[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        take = wall & (owner < 0) & (cand >= 0)
        owner[take] = cand[take]
    runs: dict[tuple[int, int, int], int] = {}  # (x0, x1, owner) -> start row of the open stack
    boxes = []
    for y in range(h + 1):
        row_runs = set()
        if y < h:
            x = 0
            while x < w:
                if wall[y, x]:
                    x1 = x
                    while x1 < w and wall[y, x1] and owner[y, x1] == owner[y, x]:
                        x1 += 1
                    row_runs.add((x, x1, int(owner[y, x])))
                    x = x1
                else:
                    x += 1
        for key in list(runs):
            if key not in row_runs:
                boxes.append((key[0], runs.pop(key), key[1], y, key[2]))
        for key in row_runs:
            runs.setdefault(key, y)
    return sorted(boxes)


def _room_obstacle(rng: np.random.Generator, kind: str, x: float, y: float, yaw: float,
                   floor: Material, wall: Material) -> list[Part]:
    """The parts of one obstacle of ``kind`` centred at (x, y), turned by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)

    def at(dx: float, dy: float) -> tuple[float, float]:  # obstacle frame -> world
        return x + c * dx - s * dy, y + s * dx + c * dy

    colour = (*_hsv(rng.random(), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.9)), 1.0)
    if kind == "box":
        hx, hy, hz = rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.45)
        return [Part("box", (x, y, hz), (hx, hy, hz), kind, yaw, colour)]
    if kind == "sofa":
        length, depth = rng.uniform(1.2, 1.8), rng.uniform(0.75, 0.9)
        seat, back, arm = 0.42, rng.uniform(0.75, 0.9), 0.6
        parts = [Part("box", (*at(0.05, 0), seat / 2), (depth / 2 - 0.05, length / 2 - 0.1, seat / 2),
                      kind, yaw, colour)]
        parts.append(Part("box", (*at(-depth / 2 + 0.1, 0), back / 2), (0.1, length / 2, back / 2),
                          kind, yaw, colour))
        for side in (-1, 1):
            parts.append(Part("box", (*at(0.05, side * (length / 2 - 0.1)), arm / 2),
                              (depth / 2 - 0.05, 0.1, arm / 2), kind, yaw, colour))
        return parts
    if kind == "table":
        hx, hy = rng.uniform(0.45, 0.7), rng.uniform(0.3, 0.45)
        top, radius = rng.uniform(0.72, 0.76), rng.uniform(0.015, 0.03)
        wood = (*_hsv(rng.uniform(0.05, 0.12), rng.uniform(0.3, 0.7), rng.uniform(0.25, 0.7)), 1.0)
        parts = [Part("box", (x, y, top - 0.02), (hx, hy, 0.02), kind, yaw, wood)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(Part("cylinder", (*at(sx * (hx - 0.06), sy * (hy - 0.06)), (top - 0.04) / 2),
                                  (radius, (top - 0.04) / 2), kind, 0.0, wood))
        return parts
    if kind == "chair":
        half, seat, radius = rng.uniform(0.2, 0.24), rng.uniform(0.44, 0.48), 0.015
        parts = [Part("box", (x, y, seat - 0.02), (half, half, 0.02), kind, yaw, colour)]
        parts.append(Part("box", (*at(-half + 0.015, 0), seat + 0.2), (0.015, half, 0.18),
                          kind, yaw, colour))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(Part("cylinder", (*at(sx * (half - 0.03), sy * (half - 0.03)),
                                               (seat - 0.04) / 2),
                                  (radius, (seat - 0.04) / 2), kind, 0.0, colour))
        return parts
    if kind == "low_contrast":  # coloured like the floor or the walls around it
        base = floor.rgb1 if rng.random() < 0.5 else wall.rgb1
        tint = tuple(float(np.clip(v * rng.uniform(0.92, 1.08), 0, 1)) for v in base)
        if rng.random() < 0.5:
            hx, hy, hz = rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.5)
            return [Part("box", (x, y, hz), (hx, hy, hz), kind, yaw, (*tint, 1.0))]
        r, hz = rng.uniform(0.12, 0.25), rng.uniform(0.2, 0.5)
        return [Part("cylinder", (x, y, hz), (r, hz), kind, 0.0, (*tint, 1.0))]
    if kind == "glass":
        half, hz = rng.uniform(0.4, 0.8), rng.uniform(0.5, 0.7)
        return [Part("box", (x, y, hz), (0.01, half, hz), kind, yaw, GLASS_RGBA)]
    raise ValueError(f"unknown obstacle kind {kind!r}")


OBSTACLE_KINDS = {  # kind -> relative frequency
    "box": 0.2, "sofa": 0.12, "table": 0.2, "chair": 0.16, "low_contrast": 0.16, "glass": 0.16,
}


def generate_scene(seed: int, rows: int | None = None, cols: int | None = None,
                   obstacles: tuple[int, int] = (1, 4)) -> Scene:
    """Build a scene from ``seed`` (the same arguments always give the same scene).

    Args:
        seed: the scene's seed.
        rows, cols: room slots (each 6 m square); by default drawn from the seed among
            1 x 2, 2 x 2, 1 x 3 and 2 x 3.
        obstacles: (min, max) obstacles tried per room; about one more in large rooms.
    """
    rng = np.random.default_rng([seed, 20250401])
    if rows is None or cols is None:
        rows, cols = [(1, 2), (2, 2), (1, 3), (2, 3)][int(rng.integers(4))]
    if rows < 1 or cols < 1 or rows * cols < 2:
        raise ValueError(f"a scene needs at least two room slots, got rows {rows}, cols {cols}")
    free, region, rooms, corridors = _layout(rng, rows, cols)
    size = (cols * SLOT * TILE, rows * SLOT * TILE)

    regions: list[Region] = []
    for k, room in enumerate(rooms):
        floor, wall = _region_looks(rng, f"room{k}", "room")
        rect = (room.x0 * TILE, room.y0 * TILE, room.x1 * TILE, room.y1 * TILE)
        regions.append(Region(f"room{k}", "room", (rect,), floor, wall))
    for k, (rects, _, _) in enumerate(corridors):
        floor, wall = _region_looks(rng, f"corridor{k}", "corridor")
        regions.append(Region(f"corridor{k}", "corridor",
                              tuple(tuple(v * TILE for v in r) for r in rects), floor, wall))

    parts: list[Part] = []
    # floors: thin boxes whose top is at z = 0 (corridors a hair lower, so overlaps never flicker)
    for k, reg in enumerate(regions):
        dz = 0.0 if reg.kind == "room" else 0.0005 * (k + 1)
        for x0, y0, x1, y1 in reg.rects:
            parts.append(Part("box", ((x0 + x1) / 2, (y0 + y1) / 2, -0.02 - dz),
                              ((x1 - x0) / 2, (y1 - y0) / 2, 0.02), "floor",
                              material=reg.floor.name, collides=False))
    parts.append(Part("box", (size[0] / 2, size[1] / 2, WALL_HEIGHT + 0.02),
                      (size[0] / 2, size[1] / 2, 0.02), "ceiling", rgba=(0.85, 0.85, 0.82, 1.0),
                      collides=False))
    for x0, y0, x1, y1, owner in _wall_boxes(free, region):
        parts.append(Part("box", ((x0 + x1) * TILE / 2, (y0 + y1) * TILE / 2, WALL_HEIGHT / 2),
                          ((x1 - x0) * TILE / 2, (y1 - y0) * TILE / 2, WALL_HEIGHT / 2), "wall",
                          material=regions[owner].wall.name))
    poster_materials: list[Material] = []
    parts += _posters(rng, free, region, regions, poster_materials)

    doors = [(x * TILE, y * TILE) for _, _, ds in corridors for x, y in ds]
    waypoints = []  # corridor centre points: every obstacle must leave them all reachable
    for rects, _, _ in corridors:
        for x0, y0, x1, y1 in rects:
            waypoints.append(((x0 + x1) * TILE / 2, (y0 + y1) * TILE / 2))
    centres = [((r.x0 + r.x1) * TILE / 2, (r.y0 + r.y1) * TILE / 2) for r in rooms]
    occupied = OccupancyGrid.from_parts(parts, size).occupied.astype(np.uint8)
    if not _connected(OccupancyGrid(occupied.astype(bool), GRID_RESOLUTION, (0, 0)),
                      waypoints + centres):
        raise RuntimeError(f"scene {seed}: the empty layout is not connected (a generator bug)")

    # soft turns: a 45 degree chamfer across the outer corner of some corridor turns, where it
    # neither reaches into another free area nor narrows the corridor too much
    for k, (_, corners, _) in enumerate(corridors):
        for (cx, cy), block in corners:
            if rng.random() < 0.5:
                continue
            width = block[2] - block[0]
            leg = 0.6 * width  # tiles of wall cut off on either side of the corner
            bx0, by0 = int(math.floor(cx - leg)), int(math.floor(cy - leg))
            bx1, by1 = int(math.ceil(cx + leg)), int(math.ceil(cy + leg))
            near = region[max(by0, 0):by1, max(bx0, 0):bx1]
            if np.any((near >= 0) & (near != len(rooms) + k)):
                continue
            half = leg * TILE / math.sqrt(2.0)
            chamfer = Part("box", (cx * TILE, cy * TILE, WALL_HEIGHT / 2),
                           (half, half, WALL_HEIGHT / 2), "chamfer", math.pi / 4,
                           material=regions[len(rooms) + k].wall.name)
            mask = occupied.copy()
            rasterize_part(mask, chamfer, GRID_RESOLUTION)
            if _connected(OccupancyGrid(mask.astype(bool), GRID_RESOLUTION, (0, 0)),
                          waypoints + centres):
                parts.append(chamfer)
                occupied = mask

    counts = {kind: 0 for kind in OBSTACLE_KINDS}
    for k, room in enumerate(rooms):
        parts_k, occupied = _furnish(rng, room, regions[k], occupied, size, doors, waypoints,
                                     obstacles, counts)
        parts += parts_k
    return Scene(seed, rows, cols, size, regions, parts, doors, waypoints, counts, poster_materials)


def room_scene(width: float, depth: float, obstacles: list[Part] | tuple[Part, ...] = (),
               seed: int = 0) -> Scene:
    """A single empty room of ``width`` x ``depth`` metres plus the given obstacle parts: a
    scene whose geometry is known exactly, for tests and demos.

    The room's floor spans [0.5, 0.5 + width] x [0.5, 0.5 + depth]; 0.5 m thick walls surround
    it, so the scene is (width + 1) x (depth + 1) metres.
    """
    rng = np.random.default_rng(seed)
    floor, wall = _region_looks(rng, "room0", "room")
    x1, y1 = 0.5 + width, 0.5 + depth
    region = Region("room0", "room", ((0.5, 0.5, x1, y1),), floor, wall)
    size = (width + 1.0, depth + 1.0)
    h = WALL_HEIGHT / 2
    parts = [
        Part("box", (size[0] / 2, size[1] / 2, -0.02), (width / 2, depth / 2, 0.02), "floor",
             material=floor.name, collides=False),
        Part("box", (size[0] / 2, size[1] / 2, WALL_HEIGHT + 0.02),
             (size[0] / 2, size[1] / 2, 0.02), "ceiling", rgba=(0.85, 0.85, 0.82, 1.0),
             collides=False),
        Part("box", (0.25, size[1] / 2, h), (0.25, size[1] / 2, h), "wall", material=wall.name),
        Part("box", (x1 + 0.25, size[1] / 2, h), (0.25, size[1] / 2, h), "wall",
             material=wall.name),
        Part("box", (size[0] / 2, 0.25, h), (width / 2, 0.25, h), "wall", material=wall.name),
        Part("box", (size[0] / 2, y1 + 0.25, h), (width / 2, 0.25, h), "wall",
             material=wall.name),
        *obstacles,
    ]
    counts = {kind: sum(p.category == kind for p in obstacles) for kind in OBSTACLE_KINDS}
    return Scene(seed, 1, 1, size, [region], parts, [], [((0.5 + x1) / 2, (0.5 + y1) / 2)],
                 counts)


def _connected(grid: OccupancyGrid, points: list[tuple[float, float]]) -> bool:
    """All points lie in the reachable area at the planner's clearance."""
    ok = grid.reachable(PLAN_CLEARANCE)
    return all(ok[grid.to_cell(x, y)] for x, y in points)


def _posters(rng: np.random.Generator, free: np.ndarray, region: np.ndarray,
             regions: list[Region], materials: list[Material]) -> list[Part]:
    """Two to four posters per room and up to one per corridor, on wall faces."""
    h, w = free.shape
    parts = []
    for k, reg in enumerate(regions):
        count = int(rng.integers(2, 5)) if reg.kind == "room" else int(rng.integers(0, 2))
        # faces: (free tile, direction to the wall tile) pairs of this region
        faces = []
        ys, xs = np.nonzero(region == k)
        for y, x in zip(ys, xs):
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                nx, ny = x + dx, y + dy
                if 0 <= nx < w and 0 <= ny < h and not free[ny, nx]:
                    faces.append((x, y, dx, dy))
        if not faces:
            continue
        for p, f in enumerate(rng.choice(len(faces), size=min(count, len(faces)), replace=False)):
            x, y, dx, dy = faces[int(f)]
            cx = (x + 0.5 + dx * 0.5) * TILE - dx * 0.006
            cy = (y + 0.5 + dy * 0.5) * TILE - dy * 0.006
            half_w, half_h = rng.uniform(0.12, 0.22), rng.uniform(0.12, 0.3)
            z = rng.uniform(0.45, 1.3)
            name = f"poster_{reg.name}_{p}"
            materials.append(Material(
                name=name, pattern=str(rng.choice(["blobs", "blobs", "checker", "stripes"])),
                rgb1=_hsv(rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.4, 1.0)),
                rgb2=_hsv(rng.random(), rng.uniform(0.5, 1.0), rng.uniform(0.2, 1.0)),
                period=2 * half_w, seed=int(rng.integers(2**31))))
            size = (0.005, half_w, half_h) if dx else (half_w, 0.005, half_h)
            parts.append(Part("box", (cx, cy, z), size, "poster", material=name, collides=False))
    return parts


def _furnish(rng: np.random.Generator, room: _Room, reg: Region, occupied: np.ndarray,
             size: tuple[float, float], doors: list[tuple[float, float]],
             waypoints: list[tuple[float, float]], limits: tuple[int, int],
             counts: dict[str, int]) -> tuple[list[Part], np.ndarray]:
    """Place a room's obstacles; each is kept only if it stays 0.25 m clear of everything else
    and 0.8 m clear of the doors, and leaves all corridors reachable and most of the room too."""
    res = GRID_RESOLUTION
    x0, y0, x1, y1 = room.x0 * TILE, room.y0 * TILE, room.x1 * TILE, room.y1 * TILE
    area = (x1 - x0) * (y1 - y0)
    wanted = int(rng.integers(limits[0], limits[1] + 1)) + int(area > 10.0)
    room_mask = np.zeros_like(occupied, dtype=bool)
    room_mask[int(y0 / res):int(y1 / res), int(x0 / res):int(x1 / res)] = True
    kinds, probs = list(OBSTACLE_KINDS), np.array(list(OBSTACLE_KINDS.values()))
    spacing = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))  # 0.25 m at 0.1 m cells
    kept: list[Part] = []
    for _ in range(wanted):
        for _attempt in range(15):
            kind = str(rng.choice(kinds, p=probs / probs.sum()))
            yaw = float(rng.choice([0.0, math.pi / 2])) + float(rng.normal(0, 0.3))
            x, y = rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(y0 + 0.3, y1 - 0.3)
            parts = _room_obstacle(rng, kind, x, y, yaw, reg.floor, reg.wall)
            mask = np.zeros_like(occupied)
            for part in parts:
                if part.blocks_robot():
                    rasterize_part(mask, part, res)
            if not mask.any() or np.any(mask.astype(bool) & ~room_mask):
                continue
            if np.any(mask & cv2.dilate(occupied, spacing)):
                continue
            cells = np.argwhere(mask)
            centres = (cells[:, ::-1] + 0.5) * res
            if any(np.min(np.hypot(*(centres - d).T)) < 0.8 for d in doors):
                continue
            grid = OccupancyGrid((occupied | mask).astype(bool), res, (0.0, 0.0))
            if not _connected(grid, waypoints):
                continue
            reach = grid.reachable(PLAN_CLEARANCE)
            room_free = grid.free(PLAN_CLEARANCE) & room_mask
            if reach[room_free].mean() < 0.6:
                continue
            occupied = occupied | mask
            kept += parts
            counts[kind] += 1
            break
    return kept, occupied


