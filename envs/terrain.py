"""The paper's confined terrains: a tunnel with pyramid matrices on its floor and its ceiling.

Per environment a 2 × n_r × n_c matrix of pyramids (u = 0 floor, u = 1 ceiling), n_r = 3 rows
along x and n_c = 2 / 3 / 4 columns along y for easy / medium / hard, over 2.5 m × 1.5 m centred
at the origin. Every parameter follows the paper's table:

    x = Δx·(i − (n_r − 1)/2) + U(−0.3, 0.3)      Δx = 2.5 / n_r
    y = Δy·(j − (n_c − 1)/2) + U(−0.3, 0.3)      Δy = 1.5 / n_c
    z = 0.5·u,   l, w ~ U(0.2, 0.4),   |h| ~ U(0.15, 0.35)

The table writes h = (2u − 1)·U(0.15, 0.35) and says that a negative h hangs from the ceiling;
the two agree only if the floor tips point up, so here h > 0 on the floor and h < 0 on the
ceiling, i.e. h = (1 − 2u)·U(0.15, 0.35). A pyramid has a rectangular l × w base centred at (x, y, z) and its tip at (x, y, z + h); a
ceiling pyramid (h < 0) hangs down. The floor is z = 0, the ceiling z = 0.5 m, and side walls
bound the tunnel at |y| = wall_y; the robot starts at (−1.75, 0) and its goal is (+1.75, 0).

Slots: every environment has ``MAX_PYRAMIDS`` = 24 slots, slot = u·12 + i·4 + j, and ``mask``
marks the slots in use (12 / 18 / 24 for easy / medium / hard).

``python -m envs.terrain --level hard --seed 0 --image hard.png --mesh hard.glb`` draws one
environment; ``--num-envs 1000 --stats`` prints per-parameter statistics as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import warp as wp

from dexloco.streams import launch, warp_arrays

LEVEL_COLUMNS = {"easy": 2, "medium": 3, "hard": 4}
LEVELS = tuple(LEVEL_COLUMNS)
N_ROWS = 3
MAX_COLUMNS = 4
SLOTS_PER_LAYER = N_ROWS * MAX_COLUMNS
MAX_PYRAMIDS = 2 * SLOTS_PER_LAYER
AREA = (2.5, 1.5)
JITTER = 0.3
BASE_RANGE = (0.2, 0.4)
TIP_RANGE = (0.15, 0.35)
CEILING_HEIGHT = 0.5
WALL_Y = 1.0
START_XY = (-1.75, 0.0)
GOAL_XY = (1.75, 0.0)
FIELDS = ("x", "y", "z", "l", "w", "h")


@wp.kernel
def _surfaces_kernel(pyramids: wp.array3d(dtype=wp.float32), mask: wp.array2d(dtype=wp.bool),
                     env_ids: wp.array(dtype=wp.int64), xy: wp.array3d(dtype=wp.float32), ceiling_z: wp.float32,
                     wall_y: wp.float32, out: wp.array3d(dtype=wp.float32)):
    """Floor and ceiling height at one query point: each layer's largest pyramid protrusion
    |h|·(1 − max(|dx|/(l/2), |dy|/(w/2))), floor up from 0 and ceiling down from ``ceiling_z``;
    solid (both ``ceiling_z``) inside a side wall.

    One thread per (env, point) reading its env's 24 slots: the torch version broadcast every
    point against every slot and wrote ~10 temporaries of K·P·24 floats per query, which made
    the planner's replan 7 % of a graphed env step on an H200."""
    k, p = wp.tid()
    e = env_ids[k]
    if e < wp.int64(0) or e >= wp.int64(pyramids.shape[0]):  # checked here: a host-side check would sync each step
        out[k, p, 0] = wp.nan
        out[k, p, 1] = wp.nan
        return
    x = xy[k, p, 0]
    y = xy[k, p, 1]
    floor_rise = float(0.0)
    ceiling_rise = float(0.0)
    for s in range(MAX_PYRAMIDS):
        if mask[e, s]:
            dx = wp.abs(x - pyramids[e, s, 0]) / (0.5 * pyramids[e, s, 3])
            dy = wp.abs(y - pyramids[e, s, 1]) / (0.5 * pyramids[e, s, 4])
            rise = wp.abs(pyramids[e, s, 5]) * wp.max(1.0 - wp.max(dx, dy), 0.0)
            if s < SLOTS_PER_LAYER:
                floor_rise = wp.max(floor_rise, rise)
            else:
                ceiling_rise = wp.max(ceiling_rise, rise)
    floor = floor_rise
    ceiling = ceiling_z - ceiling_rise
    if wp.abs(y) >= wall_y:
        floor = ceiling_z
        ceiling = ceiling_z
    out[k, p, 0] = floor
    out[k, p, 1] = ceiling


@dataclass
class Terrain:
    """A batch of confined environments.

    Attributes:
        pyramids: (num_envs, 24, 6) float32 of (x, y, z, l, w, h) per slot.
        mask: (num_envs, 24) bool, the slots holding a pyramid.
        level: the level name of each environment.
        ceiling_z: height of the flat ceiling (m).
        wall_y: the side walls stand at |y| = wall_y (m).
    """

    pyramids: torch.Tensor
    mask: torch.Tensor
    level: list[str]
    ceiling_z: float = CEILING_HEIGHT
    wall_y: float = WALL_Y
    start_xy: tuple[float, float] = START_XY
    goal_xy: tuple[float, float] = GOAL_XY
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.pyramids = torch.as_tensor(self.pyramids, dtype=torch.float32)
        self.mask = torch.as_tensor(self.mask, dtype=torch.bool)
        self.level = [str(v) for v in self.level]
        n = self.pyramids.shape[0]
        if self.pyramids.ndim != 3 or self.pyramids.shape[1:] != (MAX_PYRAMIDS, 6):
            raise ValueError(f"pyramids must have shape (num_envs, {MAX_PYRAMIDS}, 6), got {tuple(self.pyramids.shape)}")
        if tuple(self.mask.shape) != (n, MAX_PYRAMIDS):
            raise ValueError(f"mask must have shape ({n}, {MAX_PYRAMIDS}), got {tuple(self.mask.shape)}")
        if len(self.level) != n:
            raise ValueError(f"level names {len(self.level)} for {n} environments")
        if n == 0:
            raise ValueError("a terrain needs at least one environment")
        if not torch.isfinite(self.pyramids[self.mask]).all():
            raise ValueError("pyramid parameters must be finite")
        used = self.pyramids[self.mask]
        if (used[:, 3:5] <= 0).any():
            raise ValueError("pyramid base length and width must be positive")
        if self.wall_y <= 0 or self.ceiling_z <= 0:
            raise ValueError("wall_y and ceiling_z must be positive")

    # ------------------------------------------------------------------ basics
    @property
    def num_envs(self) -> int:
        return self.pyramids.shape[0]

    @property
    def level_ids(self) -> torch.Tensor:
        """Index of each environment's level in ``LEVELS`` (unknown names map to -1)."""
        return torch.tensor([LEVELS.index(v) if v in LEVELS else -1 for v in self.level], dtype=torch.long)

    def subset(self, env_ids: Sequence[int] | torch.Tensor) -> Terrain:
        ids = torch.as_tensor(env_ids, dtype=torch.long)
        return Terrain(self.pyramids[ids].clone(), self.mask[ids].clone(), [self.level[i] for i in ids.tolist()],
                       self.ceiling_z, self.wall_y, self.start_xy, self.goal_xy)

    @staticmethod
    def concat(parts: Sequence[Terrain]) -> Terrain:
        first = parts[0]
        return Terrain(torch.cat([p.pyramids for p in parts]), torch.cat([p.mask for p in parts]),
                       [v for p in parts for v in p.level], first.ceiling_z, first.wall_y,
                       first.start_xy, first.goal_xy)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the terrain as ``.npz`` (the layout ``Terrain.load`` and ``benchmark.py terrain=`` read)."""
        np.savez(path, pyramids=self.pyramids.numpy(), mask=self.mask.numpy(), level=np.array(self.level),
                 ceiling_z=self.ceiling_z, wall_y=self.wall_y)

    @staticmethod
    def load(path: str | Path) -> Terrain:
        """Read a ``.npz`` with ``pyramids`` (E, 24, 6), ``mask`` (E, 24) and ``level`` (E,) arrays."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"terrain file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = {"pyramids", "mask", "level"} - set(f.files)
                if missing:
                    raise ValueError(f"terrain file {path} lacks arrays {sorted(missing)}")
                return Terrain(torch.from_numpy(f["pyramids"].astype(np.float32)), torch.from_numpy(f["mask"]),
                               list(f["level"]), float(f.get("ceiling_z", CEILING_HEIGHT)),
                               float(f.get("wall_y", WALL_Y)))
        except (OSError, ValueError, KeyError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(("terrain file", "pyramids", "mask", "level")):
                raise
            raise ValueError(f"cannot read terrain file {path}: {exc}") from exc

    # ------------------------------------------------------------------ heights
    def _on(self, device: torch.device) -> tuple[wp.array, wp.array]:
        """Pyramids and mask on ``device`` as Warp arrays, made once per device (each wrapper keeps
        its tensor alive) rather than on every query of the env step."""
        key = str(device)
        if key not in self._cache:
            self._cache[key] = tuple(warp_arrays((self.pyramids, self.mask), device))
        return self._cache[key]

    def _surfaces(self, env_ids: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """Floor and ceiling height at ``xy`` (K, P, 2) of envs ``env_ids`` (K,), (K, P, 2)."""
        xy = torch.as_tensor(xy, dtype=torch.float32)
        env_ids = torch.as_tensor(env_ids, dtype=torch.long, device=xy.device)
        if xy.ndim != 3 or xy.shape[-1] != 2 or xy.shape[0] != env_ids.shape[0]:
            raise ValueError(f"xy must be (len(env_ids), P, 2), got {tuple(xy.shape)} for {env_ids.shape[0]} envs")
        out = torch.empty(xy.shape, dtype=torch.float32, device=xy.device)
        if out.numel():
            pyramids, mask = self._on(xy.device)
            launch(_surfaces_kernel, xy.shape[:2], xy.device,
                   inputs=[pyramids, mask, wp.from_torch(env_ids.contiguous()), wp.from_torch(xy.contiguous()),
                           self.ceiling_z, self.wall_y],
                   outputs=[wp.from_torch(out)])
        return out

    def floor_height(self, env_ids: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """Floor height (m) at world points ``xy`` (K, P, 2) of environments ``env_ids`` (K,) → (K, P).

        Inside a side wall (|y| ≥ wall_y) floor and ceiling both read ``ceiling_z``: solid. An env
        id outside ``[0, num_envs)`` reads NaN.
        """
        return self._surfaces(env_ids, xy)[..., 0]

    def ceiling_height(self, env_ids: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """Ceiling height (m) at ``xy`` (K, P, 2) → (K, P); inside a wall it equals the floor."""
        return self._surfaces(env_ids, xy)[..., 1]

    def floor_and_ceiling(self, env_ids: torch.Tensor, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``floor_height`` and ``ceiling_height`` at the same points, from one kernel launch."""
        both = self._surfaces(env_ids, xy)
        return both[..., 0], both[..., 1]

    # ------------------------------------------------------------------ geometry
    def pyramid_vertices(self, env_id: int) -> list[np.ndarray]:
        """The five vertices (base corners, then tip) of each present pyramid of one env, world frame."""
        out = []
        for slot in torch.nonzero(self.mask[env_id]).flatten().tolist():
            out.append(pyramid_vertices(self.pyramids[env_id, slot].numpy()))
        return out

    def to_trimesh(self, env_id: int, length: float = 5.0):
        """A trimesh Scene of one environment: floor, ceiling, walls and pyramids."""
        import trimesh

        scene = trimesh.Scene()
        t = 0.02
        slab = (length, 2 * self.wall_y + 0.2, t)

        def box(extents, centre, colour, name):
            mesh = trimesh.creation.box(extents=extents)
            mesh.apply_translation(centre)
            mesh.visual.vertex_colors = colour
            scene.add_geometry(mesh, geom_name=name)

        box(slab, (0, 0, -t / 2), (150, 150, 150, 255), "floor")
        box(slab, (0, 0, self.ceiling_z + t / 2), (150, 150, 200, 80), "ceiling")
        for side in (-1, 1):
            box((length, t, self.ceiling_z), (0, side * (self.wall_y + t / 2), self.ceiling_z / 2),
                (120, 120, 120, 120), f"wall{'+' if side > 0 else '-'}")
        for k, verts in enumerate(self.pyramid_vertices(env_id)):
            faces = PYRAMID_FACES if verts[4, 2] > verts[0, 2] else PYRAMID_FACES[:, ::-1]  # outward normals
            mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
            mesh.visual.vertex_colors = (200, 120, 60, 255) if verts[4, 2] > verts[0, 2] else (60, 120, 200, 255)
            scene.add_geometry(mesh, geom_name=f"pyramid{k}")
        return scene


# tip is vertex 4; the base is two triangles, the sides four; outward for an upward tip
PYRAMID_FACES = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]], dtype=np.int64)


def pyramid_vertices(params: np.ndarray, local: bool = False) -> np.ndarray:
    """(5, 3) vertices of a pyramid (x, y, z, l, w, h): the base corners, then the tip.

    With ``local`` the base centre is the origin (the frame the physics meshes are authored in).
    """
    x, y, z, l, w, h = (float(v) for v in params)
    if local:
        x = y = z = 0.0
    a, b = l / 2, w / 2
    return np.array([[x - a, y - b, z], [x + a, y - b, z], [x + a, y + b, z], [x - a, y + b, z], [x, y, z + h]])


def _parse_levels(levels) -> list[tuple[str, int]]:
    if isinstance(levels, str):
        levels = {levels: 1}
    elif isinstance(levels, tuple) and len(levels) == 2 and isinstance(levels[0], str):
        levels = {levels[0]: levels[1]}
    if not isinstance(levels, Mapping):
        raise TypeError(f"levels must be a level name, a (name, count) pair or a mapping, got {levels!r}")
    out = []
    for name, count in levels.items():
        if name not in LEVEL_COLUMNS:
            raise ValueError(f"unknown level {name!r}; known levels: {', '.join(LEVELS)}")
        if not isinstance(count, (int, np.integer)) or count < 0:
            raise ValueError(f"level {name!r}: count must be a non-negative integer, got {count!r}")
        if count:
            out.append((name, int(count)))
    if not out:
        raise ValueError("levels asks for no environments")
    return out


def generate(levels, seed: int = 0, *, wall_y: float = WALL_Y, ceiling_z: float = CEILING_HEIGHT) -> Terrain:
    """Sample environments with the paper's distributions.

    Args:
        levels: a level name (one env), a ``(name, count)`` pair, or a mapping such as
            ``{"easy": 1000, "medium": 1500, "hard": 1500}`` (environments in that order).
        seed: seeds a private generator; the same seed gives the same terrains on any machine.
    """
    gen = torch.Generator().manual_seed(int(seed))
    parts = []
    for name, count in _parse_levels(levels):
        parts.append(_sample_level(name, count, gen, ceiling_z))
    pyr = torch.cat([p[0] for p in parts])
    mask = torch.cat([p[1] for p in parts])
    names = [name for name, count in _parse_levels(levels) for _ in range(count)]
    return Terrain(pyr, mask, names, ceiling_z=ceiling_z, wall_y=wall_y)


def _sample_level(name: str, count: int, gen: torch.Generator, ceiling_z: float):
    n_c = LEVEL_COLUMNS[name]
    dx, dy = AREA[0] / N_ROWS, AREA[1] / n_c
    u = torch.arange(2).view(2, 1, 1).float()
    i = torch.arange(N_ROWS).view(1, N_ROWS, 1).float()
    j = torch.arange(MAX_COLUMNS).view(1, 1, MAX_COLUMNS).float()
    shape = (count, 2, N_ROWS, MAX_COLUMNS)

    def uniform(lo, hi):
        return lo + (hi - lo) * torch.rand(shape, generator=gen)

    x = dx * (i - (N_ROWS - 1) / 2) + uniform(-JITTER, JITTER)
    y = dy * (j - (n_c - 1) / 2) + uniform(-JITTER, JITTER)
    z = (ceiling_z * u).expand(shape)
    l = uniform(*BASE_RANGE)
    w = uniform(*BASE_RANGE)
    h = (1 - 2 * u) * uniform(*TIP_RANGE)  # floor tips up, ceiling tips down
    pyr = torch.stack([x, y, z, l, w, h], dim=-1).reshape(count, MAX_PYRAMIDS, 6)
    mask = (j < n_c).expand(shape).reshape(count, MAX_PYRAMIDS)
    pyr = torch.where(mask[..., None], pyr, torch.zeros(()))
    return pyr, mask


# ---------------------------------------------------------------------- command line
def statistics(terrain: Terrain) -> dict:
    """Per-parameter min / max / mean over all present pyramids, per layer for z and h."""
    used = terrain.pyramids[terrain.mask]
    floor = used[:, 2] < terrain.ceiling_z / 2
    stats: dict = {"num_envs": terrain.num_envs, "pyramids_per_env": terrain.mask.sum(1).float().mean().item()}
    for k, name in enumerate(FIELDS):
        for tag, sel in (("floor", floor), ("ceiling", ~floor)):
            v = used[sel, k]
            stats[f"{name}_{tag}"] = {"min": round(v.min().item(), 4), "max": round(v.max().item(), 4),
                                      "mean": round(v.mean().item(), 4)}
    return stats


def draw(terrain: Terrain, env_id: int, path: str | Path, trunk_path: np.ndarray | None = None,
         resolution: float = 0.01) -> None:
    """Floor and ceiling height maps side by side plus a 3D view; optionally a trunk path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    xs = np.arange(-2.2, 2.2 + 1e-9, resolution)
    ys = np.arange(-terrain.wall_y - 0.05, terrain.wall_y + 0.05 + 1e-9, resolution)
    gx, gy = np.meshgrid(xs, ys)
    pts = torch.tensor(np.stack([gx, gy], -1).reshape(1, -1, 2), dtype=torch.float32)
    ids = torch.tensor([env_id])
    floor = terrain.floor_height(ids, pts).reshape(gx.shape).numpy()
    ceil = terrain.ceiling_height(ids, pts).reshape(gx.shape).numpy()
    fig = plt.figure(figsize=(15, 4.5))
    extent = (xs[0], xs[-1], ys[0], ys[-1])
    for k, (title, img) in enumerate((("floor height (m)", floor), ("ceiling height (m)", ceil))):
        ax = fig.add_subplot(1, 3, k + 1)
        im = ax.imshow(img, origin="lower", extent=extent, vmin=0.0, vmax=terrain.ceiling_z, cmap="viridis")
        ax.set_title(title)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        for pt, mk in ((terrain.start_xy, "o"), (terrain.goal_xy, "*")):
            ax.plot(*pt, mk, color="red", ms=9)
        if trunk_path is not None:
            ax.plot(trunk_path[:, 0], trunk_path[:, 1], color="white", lw=1.5)
        fig.colorbar(im, ax=ax, fraction=0.03)
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    polys, colours = [], []
    for verts in terrain.pyramid_vertices(env_id):
        for face in PYRAMID_FACES[2:]:
            polys.append(verts[face])
            colours.append("tab:orange" if verts[4, 2] > verts[0, 2] else "tab:blue")
    ax.add_collection3d(Poly3DCollection(polys, facecolors=colours, edgecolor="k", linewidths=0.2, alpha=0.9))
    if trunk_path is not None and trunk_path.shape[1] >= 3:
        ax.plot(trunk_path[:, 0], trunk_path[:, 1], trunk_path[:, 2], color="red")
    ax.set_xlim(-2.2, 2.2)
    ax.set_ylim(-terrain.wall_y, terrain.wall_y)
    ax.set_zlim(0, terrain.ceiling_z)
    ax.set_box_aspect((4.4, 2 * terrain.wall_y, terrain.ceiling_z))
    ax.set_title(f"env {env_id} ({terrain.level[env_id]})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs.terrain", description=__doc__.split("\n")[0])
    parser.add_argument("--level", default="hard", choices=LEVELS)
    parser.add_argument("--num-envs", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env-id", type=int, default=0)
    parser.add_argument("--image", help="write a PNG of one environment")
    parser.add_argument("--mesh", help="write one environment as a mesh file (.glb, .obj, .ply, .stl)")
    parser.add_argument("--stats", action="store_true", help="print per-parameter statistics as JSON")
    args = parser.parse_args(argv)
    if args.num_envs < 1:
        parser.error("--num-envs must be >= 1")
    if not 0 <= args.env_id < args.num_envs:
        parser.error(f"--env-id must be in [0, {args.num_envs})")
    terrain = generate({args.level: args.num_envs}, seed=args.seed)
    if args.image:
        draw(terrain, args.env_id, args.image)
        print(f"wrote {args.image}")
    if args.mesh:
        terrain.to_trimesh(args.env_id).export(args.mesh)
        print(f"wrote {args.mesh}")
    if args.stats or not (args.image or args.mesh):
        print(json.dumps(statistics(terrain)))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
