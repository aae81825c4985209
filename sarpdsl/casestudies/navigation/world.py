"""A hospital-like floor built from boxes, its exact 2D geometry and its occupancy grid.

Every obstacle is an upright box standing on the floor and taller than the lidar plane, so the
world is exactly 2D at the lidar height: a box is (centre (2,), half-extents (2,), yaw) plus a
height used only for drawing it in pybullet. Geometry helpers here are exact for rotated boxes:

* `box_distances(world, points (N, 2)) -> (N, B)` signed distance from each point to each box
  (negative inside);
* `cast_rays(world, origins (N, 2), angles (N, R), max_range) -> (N, R)` distance to the first box
  along each ray (0 when the origin is inside a box), capped at ``max_range``.

`build_world(world_seed)` lays out the floor (metres, x east, y north; the floor is
[0, 20] x [0, 14]):

* north wing: four patient rooms (y in [9, 14]) with 1.2 m doorways onto a 2 m east-west corridor
  (y in [7, 9]); each room holds a bed, a bedside cabinet and a chair;
* south-west: an open ward / lobby (x in [0, 14], y in [0, 7]) joined to the corridor by a 3 m
  opening; beds along the south wall, carts, chairs, a pillar, a desk and a plant between the start
  poses (west) and the goals (east), so that the straight line from a start to a goal hits clutter;
* south-east: a treatment room (x in [14, 20]) with a doorway from the lobby and one from the corridor.

The START SET holds two poses at the lobby's west end and the GOAL SET six goals: four at the
lobby's east end, one between the south beds and one in the corridor behind the opening
(`World.starts`, `World.goals`). ``world_seed=0`` is the canonical layout; other
seeds move and turn the movable clutter (beds, carts, chairs, plants, cabinets) at random, keeping
the start and goal areas free and every start-goal pair connected for the planner (on the inflated
grid) without leaving the lobby and the corridor (no forced detour through the treatment room).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sarpdsl.errors import DataError

__all__ = [
    "Box",
    "World",
    "build_world",
    "box_distances",
    "cast_rays",
    "FLOOR",
    "GRID_RESOLUTION",
    "TASK_REGION",
    "world_connected",
]

FLOOR = (0.0, 20.0, 0.0, 14.0)  # x_min, x_max, y_min, y_max (m)
GRID_RESOLUTION = 0.05  # occupancy-grid cell size (m)
WALL = 0.1  # wall half-thickness (m)
_MOVABLE = ("bed", "cart", "chair", "plant", "cabinet")


@dataclass(frozen=True)
class Box:
    """An upright box: centre (x, y) m, half-extents (hx, hy) m in its own frame, yaw rad, height m."""

    kind: str
    x: float
    y: float
    hx: float
    hy: float
    yaw: float = 0.0
    height: float = 1.0


@dataclass
class World:
    """The floor: boxes, occupancy data, the start set and the goal set.

    Arrays (B = number of boxes): ``centres`` (B, 2), ``half`` (B, 2), ``yaw`` (B,), ``cos``/``sin``
    (B,) of the yaw. ``starts`` (2, 3) rows (x, y, theta); ``goals`` (6, 2) rows (x, y).
    """

    boxes: list[Box]
    starts: np.ndarray
    goals: np.ndarray
    world_seed: int = 0
    bounds: tuple[float, float, float, float] = FLOOR
    centres: np.ndarray = field(init=False, repr=False)
    half: np.ndarray = field(init=False, repr=False)
    yaw: np.ndarray = field(init=False, repr=False)
    cos: np.ndarray = field(init=False, repr=False)
    sin: np.ndarray = field(init=False, repr=False)
    _clearance: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.centres = np.array([[b.x, b.y] for b in self.boxes], dtype=float).reshape(-1, 2)
        self.half = np.array([[b.hx, b.hy] for b in self.boxes], dtype=float).reshape(-1, 2)
        self.yaw = np.array([b.yaw for b in self.boxes], dtype=float)
        self.cos, self.sin = np.cos(self.yaw), np.sin(self.yaw)
        self.starts = np.asarray(self.starts, dtype=float).reshape(-1, 3)
        self.goals = np.asarray(self.goals, dtype=float).reshape(-1, 2)

    # ------------------------------------------------------------------ grid
    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows along y, columns along x) of the occupancy grid."""
        x0, x1, y0, y1 = self.bounds
        return round((y1 - y0) / GRID_RESOLUTION), round((x1 - x0) / GRID_RESOLUTION)

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) world coordinates of every grid cell centre; cell (i, j) is row i (y), column j (x)."""
        x0, _, y0, _ = self.bounds
        h, w = self.grid_shape
        xs = x0 + (np.arange(w) + 0.5) * GRID_RESOLUTION
        ys = y0 + (np.arange(h) + 0.5) * GRID_RESOLUTION
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)

    def clearance_grid(self) -> np.ndarray:
        """(H, W) exact distance (m) from each cell centre to the nearest box (negative inside one). Cached."""
        if self._clearance is None:
            pts = self.cell_centres().reshape(-1, 2)
            out = np.empty(len(pts))
            for i in range(0, len(pts), 8192):  # chunks keep the (chunk, B) temporaries small
                out[i : i + 8192] = box_distances(self, pts[i : i + 8192]).min(axis=1)
            self._clearance = out.reshape(self.grid_shape)
        return self._clearance

    def occupancy_grid(self, inflate: float = 0.0) -> np.ndarray:
        """(H, W) bool, True where a cell centre is within ``inflate`` m of a box (or inside one)."""
        return self.clearance_grid() < inflate

    def to_cell(self, xy: np.ndarray) -> tuple[int, int]:
        """Grid (row, column) of a world point (2,)."""
        x0, _, y0, _ = self.bounds
        h, w = self.grid_shape
        j = int(np.clip((xy[0] - x0) // GRID_RESOLUTION, 0, w - 1))
        i = int(np.clip((xy[1] - y0) // GRID_RESOLUTION, 0, h - 1))
        return i, j

    def to_point(self, cell: tuple[int, int]) -> np.ndarray:
        """World (x, y) of a grid cell's centre."""
        x0, _, y0, _ = self.bounds
        return np.array([x0 + (cell[1] + 0.5) * GRID_RESOLUTION, y0 + (cell[0] + 0.5) * GRID_RESOLUTION])

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(N,) exact distance from each point (N, 2) to the nearest box (negative inside)."""
        return box_distances(self, np.asarray(points, dtype=float).reshape(-1, 2)).min(axis=1)

    def free_mask(self, min_clearance: float) -> np.ndarray:
        """(H, W) bool: cells whose centre is at least ``min_clearance`` m from every box."""
        return self.clearance_grid() >= min_clearance

    # ------------------------------------------------------------------ tasks
    def sample_tasks(
        self,
        n: int,
        seed: int,
        *,
        start_jitter: float = 0.25,
        heading_jitter: float = 0.5,
        goal_jitter: float = 0.25,
    ) -> dict[str, np.ndarray]:
        """Draw ``n`` test tasks from the start and goal sets with ``numpy.random.default_rng(seed)``.

        Each task picks a start pose and a goal uniformly from the sets and perturbs them uniformly
        (position by up to ``start_jitter``/``goal_jitter`` m per axis, heading by up to
        ``heading_jitter`` rad). -> {"starts": (n, 3), "goals": (n, 2), "start_index": (n,),
        "goal_index": (n,)}.
        """
        rng = np.random.default_rng(seed)
        si = rng.integers(0, len(self.starts), size=n)
        gi = rng.integers(0, len(self.goals), size=n)
        starts = self.starts[si].copy()
        starts[:, :2] += rng.uniform(-start_jitter, start_jitter, size=(n, 2))
        starts[:, 2] = _wrap(starts[:, 2] + rng.uniform(-heading_jitter, heading_jitter, size=n))
        goals = self.goals[gi] + rng.uniform(-goal_jitter, goal_jitter, size=(n, 2))
        return {"starts": starts, "goals": goals, "start_index": si, "goal_index": gi}

    def random_free_poses(self, n: int, rng: np.random.Generator, min_clearance: float = 0.5) -> np.ndarray:
        """(n, 3) poses (x, y, theta) uniform over cells at least ``min_clearance`` m from every box."""
        free = np.argwhere(self.free_mask(min_clearance))
        if len(free) == 0:
            raise DataError(f"no free cell with clearance {min_clearance} m in this world")
        cells = free[rng.integers(0, len(free), size=n)]
        x0, _, y0, _ = self.bounds
        jitter = rng.uniform(-0.5, 0.5, size=(n, 2)) * GRID_RESOLUTION
        xy = np.stack([x0 + (cells[:, 1] + 0.5) * GRID_RESOLUTION, y0 + (cells[:, 0] + 0.5) * GRID_RESOLUTION], axis=1)
        return np.concatenate([xy + jitter, rng.uniform(-np.pi, np.pi, size=(n, 1))], axis=1)

    # ------------------------------------------------------------------ pybullet
    def add_to(self, client_id: int) -> list[int]:
        """Create one static pybullet body per box in the (DIRECT) client ``client_id``; -> body ids."""
        from sarpdsl.casestudies.navigation._pb import pybullet

        p = pybullet()
        ids = []
        for b in self.boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[b.hx, b.hy, b.height / 2], physicsClientId=client_id)
            ids.append(
                p.createMultiBody(
                    baseMass=0.0,
                    baseCollisionShapeIndex=shape,
                    basePosition=[b.x, b.y, b.height / 2],
                    baseOrientation=p.getQuaternionFromEuler([0.0, 0.0, b.yaw]),
                    physicsClientId=client_id,
                )
            )
        return ids

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary: seed, bounds, box counts by kind, start and goal sets."""
        kinds: dict[str, int] = {}
        for b in self.boxes:
            kinds[b.kind] = kinds.get(b.kind, 0) + 1
        return {
            "world_seed": self.world_seed,
            "bounds": list(self.bounds),
            "n_boxes": len(self.boxes),
            "boxes_by_kind": kinds,
            "starts": self.starts.tolist(),
            "goals": self.goals.tolist(),
        }


# ---------------------------------------------------------------------- geometry


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def box_distances(world: World, points: np.ndarray) -> np.ndarray:
    """(N, B) signed Euclidean distance from points (N, 2) to every box (exact; negative inside)."""
    d = points[:, None, :] - world.centres[None, :, :]  # (N, B, 2)
    c, s = world.cos[None, :], world.sin[None, :]
    lx = np.abs(c * d[..., 0] + s * d[..., 1]) - world.half[None, :, 0]
    ly = np.abs(-s * d[..., 0] + c * d[..., 1]) - world.half[None, :, 1]
    outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
    inside = np.minimum(np.maximum(lx, ly), 0.0)
    return outside + inside


def cast_rays(world: World, origins: np.ndarray, angles: np.ndarray, max_range: float) -> np.ndarray:
    """(N, R) exact distance along each ray to the first box (slab method), capped at ``max_range``.

    origins (N, 2) world points; angles (N, R) world-frame ray directions (rad). A ray whose origin
    lies inside a box reads 0.
    """
    dx, dy = np.cos(angles), np.sin(angles)  # (N, R)
    rel = origins[:, None, :] - world.centres[None, :, :]  # (N, B, 2)
    c, s = world.cos, world.sin  # (B,)
    ox = c * rel[..., 0] + s * rel[..., 1]  # (N, B) origin in each box frame
    oy = -s * rel[..., 0] + c * rel[..., 1]
    ddx = dx[:, :, None] * c + dy[:, :, None] * s  # (N, R, B) direction in each box frame
    ddy = -dx[:, :, None] * s + dy[:, :, None] * c
    hx, hy = world.half[:, 0], world.half[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_x = 1.0 / np.where(np.abs(ddx) < 1e-12, 1e-12, ddx)
        inv_y = 1.0 / np.where(np.abs(ddy) < 1e-12, 1e-12, ddy)
        tx1 = (-hx - ox[:, None, :]) * inv_x
        tx2 = (hx - ox[:, None, :]) * inv_x
        ty1 = (-hy - oy[:, None, :]) * inv_y
        ty2 = (hy - oy[:, None, :]) * inv_y
    t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    hit = (t_far >= np.maximum(t_near, 0.0)) & (t_far > 0.0)
    t = np.where(hit, np.maximum(t_near, 0.0), np.inf)
    return np.minimum(t.min(axis=2), max_range)


# ---------------------------------------------------------------------- the layout


def _wall(x0: float, y0: float, x1: float, y1: float, height: float = 1.2) -> Box:
    """An axis-aligned wall segment from (x0, y0) to (x1, y1) (one of the two must be equal)."""
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hx = abs(x1 - x0) / 2 + WALL
    hy = abs(y1 - y0) / 2 + WALL
    return Box("wall", cx, cy, hx if x0 != x1 else WALL, hy if y0 != y1 else WALL, 0.0, height)


def _wall_with_doors(axis: str, fixed: float, lo: float, hi: float, doors: list[tuple[float, float]]) -> list[Box]:
    """Wall along ``axis`` ("x": horizontal at y=fixed) from lo to hi with door gaps (centre, width)."""
    cuts = sorted((c - w / 2, c + w / 2) for c, w in doors)
    pieces, a = [], lo
    for g0, g1 in cuts:
        if g0 - WALL > a:
            pieces.append((a, g0 - WALL))
        a = g1 + WALL
    if hi > a:
        pieces.append((a, hi))
    if axis == "x":
        return [_wall(p0, fixed, p1, fixed) for p0, p1 in pieces]
    return [_wall(fixed, p0, fixed, p1) for p0, p1 in pieces]


_STARTS = np.array([[1.5, 2.0, 0.0], [1.5, 5.2, 0.0]])
_GOALS = np.array([[12.6, 1.6], [12.6, 3.6], [12.6, 5.6], [10.6, 6.05], [5.6, 8.0], [7.6, 1.3]])


def _fixed_boxes() -> list[Box]:
    x0, x1, y0, y1 = FLOOR
    boxes = [
        _wall(x0, y0, x1, y0),
        _wall(x0, y1, x1, y1),
        _wall(x0, y0, x0, y1),
        _wall(x1, y0, x1, y1),
    ]
    # corridor north wall with the four patient-room doors, rooms' partitions
    boxes += _wall_with_doors("x", 9.0, x0, x1, [(2.5, 1.2), (7.5, 1.2), (12.5, 1.2), (17.5, 1.2)])
    for xp in (5.0, 10.0, 15.0):
        boxes.append(_wall(xp, 9.0, xp, y1))
    # corridor south wall: a 3 m opening into the lobby and a door into the treatment room
    boxes += _wall_with_doors("x", 7.0, x0, x1, [(5.5, 3.0), (17.0, 1.2)])
    # treatment-room west wall with a door from the lobby
    boxes += _wall_with_doors("y", 14.0, y0, 7.0, [(3.5, 1.2)])
    boxes.append(Box("pillar", 7.0, 3.6, 0.2, 0.2, 0.0, 2.0))
    boxes.append(Box("desk", 2.2, 6.6, 1.0, 0.3, 0.0, 0.8))
    return boxes


def _movable_boxes() -> list[Box]:
    b = []
    # lobby: a ward bay along the south wall and clutter between starts and goals
    for xb in (4.0, 9.5):
        b.append(Box("bed", xb, 0.65, 0.45, 1.0, 0.0, 0.6))
    b += [
        Box("bed", 5.2, 2.6, 1.0, 0.45, 0.0, 0.6),
        Box("cart", 4.6, 4.6, 0.35, 0.25, 0.3, 0.9),
        Box("cart", 9.6, 2.4, 0.35, 0.25, -0.4, 0.9),
        Box("chair", 9.8, 5.1, 0.25, 0.25, 0.2, 0.45),
        Box("chair", 3.3, 3.6, 0.25, 0.25, -0.3, 0.45),
        Box("plant", 11.0, 4.2, 0.25, 0.25, 0.0, 1.2),
        Box("bed", 8.3, 4.9, 0.45, 1.0, 0.15, 0.6),
        Box("cart", 11.2, 0.9, 0.35, 0.25, 0.0, 0.9),
    ]
    # patient rooms: bed, cabinet, chair
    for xr in (0.0, 5.0, 10.0, 15.0):
        b += [
            Box("bed", xr + 1.2, 12.6, 0.45, 1.0, 0.0, 0.6),
            Box("cabinet", xr + 2.2, 13.5, 0.25, 0.25, 0.0, 0.8),
            Box("chair", xr + 3.8, 11.2, 0.25, 0.25, 0.5, 0.45),
        ]
    # corridor carts against the walls
    b += [Box("cart", 9.0, 8.65, 0.35, 0.22, 0.0, 0.9), Box("cart", 14.0, 7.35, 0.35, 0.22, 0.0, 0.9)]
    # treatment room
    b += [
        Box("bed", 17.0, 2.0, 1.0, 0.45, 0.0, 0.6),
        Box("cart", 18.8, 5.5, 0.35, 0.25, 0.0, 0.9),
        Box("cabinet", 15.0, 0.6, 0.5, 0.3, 0.0, 1.8),
    ]
    return b


def _astar_connected(free: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Is cell b reachable from cell a over free cells (8-connected)? A plain A* with an octile heuristic."""
    if not (free[a] and free[b]):
        return False
    h, w = free.shape
    seen = np.zeros_like(free)
    heap = [(0.0, a)]
    while heap:
        _, (i, j) = heapq.heappop(heap)
        if (i, j) == b:
            return True
        if seen[i, j]:
            continue
        seen[i, j] = True
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ni, nj = i + di, j + dj
                if 0 <= ni < h and 0 <= nj < w and free[ni, nj] and not seen[ni, nj]:
                    heapq.heappush(heap, (abs(ni - b[0]) + abs(nj - b[1]), (ni, nj)))
    return False


_FIXED_CLEARANCE: dict[str, np.ndarray] = {}


def build_world(world_seed: int = 0, *, check_connected: bool = True) -> World:
    """The hospital floor. ``world_seed=0``: canonical; other seeds move and turn the movable clutter.

    Moved clutter keeps 0.9 m away from the start and goal sets and every start-goal pair stays
    connected within the lobby and corridor (`TASK_REGION`) on the grid inflated by the planner's
    clearance (up to 50 redraws, else DataError).
    """
    if not isinstance(world_seed, int | np.integer) or world_seed < 0:
        raise DataError(f"world_seed must be a non-negative integer, got {world_seed!r}")
    fixed, movable = _fixed_boxes(), _movable_boxes()
    if world_seed == 0:
        return World(fixed + movable, _STARTS, _GOALS, 0)
    if "fixed" not in _FIXED_CLEARANCE:  # the walls never move: their clearance grid is computed once
        _FIXED_CLEARANCE["fixed"] = World(fixed, _STARTS, _GOALS).clearance_grid()
    rng = np.random.default_rng([11, int(world_seed)])
    keep_out = np.concatenate([_STARTS[:, :2], _GOALS])
    for _ in range(50):
        moved = []
        for b in movable:
            for _try in range(20):
                nx, ny = b.x + rng.uniform(-0.8, 0.8), b.y + rng.uniform(-0.8, 0.8)
                yaw = b.yaw + rng.uniform(-0.6, 0.6)
                cand = Box(b.kind, nx, ny, b.hx, b.hy, yaw, b.height)
                probe = World([cand], _STARTS, _GOALS)
                if probe.clearance(keep_out).min() >= 0.9 and FLOOR[0] + 0.2 < nx < FLOOR[1] - 0.2:
                    break
            else:
                cand = b
            moved.append(cand)
        world = World(fixed + moved, _STARTS, _GOALS, int(world_seed))
        world._clearance = np.minimum(_FIXED_CLEARANCE["fixed"], World(moved, _STARTS, _GOALS).clearance_grid())
        if not check_connected or world_connected(world):
            return world
    raise DataError(f"world_seed {world_seed}: could not place the clutter with every start-goal pair connected")


TASK_REGION = (0.0, 14.0, 0.0, 9.0)  # x0, x1, y0, y1 (m): the lobby and the corridor west of the treatment room


def world_connected(world: World, clearance: float = 0.4, region: tuple[float, float, float, float] | None = TASK_REGION) -> bool:
    """Is every goal reachable from every start over cells at least ``clearance`` m from any box?

    With ``region`` only cells whose centre lies in that (x0, x1, y0, y1) rectangle count: the default
    keeps the routes in the lobby and the corridor, so moved clutter may not force the long detour
    through the treatment room.
    """
    free = world.free_mask(clearance)
    if region is not None:
        centres = world.cell_centres()
        x, y = centres[..., 0], centres[..., 1]
        free = free & (x >= region[0]) & (x <= region[1]) & (y >= region[2]) & (y <= region[3])
    return all(
        _astar_connected(free, world.to_cell(s[:2]), world.to_cell(g)) for s in world.starts for g in world.goals
    )
