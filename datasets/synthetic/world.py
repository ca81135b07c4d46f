"""A textured indoor world like a machine hall: floor, walls, ceiling, boxes and machines.

The world is a list of planar rectangular :class:`Face` s in the world frame ``w``
(z up, gravity along -z). Large surfaces are cut into tiles no larger than
``max_tile`` metres, so that each tile picks its own texture resolution (mip level)
for its distance from the camera. Faces are one-sided: their normal points to the
side they are seen from (into the hall for floor, walls and ceiling; out of a box).
The hall is placed around a camera path so that the camera sees texture from
every pose and never enters a box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mono_slam.datasets.synthetic.textures import MATERIALS

FLOOR, WALL, MACHINE, CRATE, CEILING, CLUTTER = range(len(MATERIALS))


@dataclass(frozen=True)
class Face:
    origin: np.ndarray  # (3,) a corner, world frame
    u: np.ndarray  # (3,) unit edge direction
    v: np.ndarray  # (3,) unit edge direction, u x v = normal (the visible side)
    size_u: float  # metres
    size_v: float
    material: int
    texel: float  # metres per texel at mip level 0
    tex_offset: tuple[float, float]  # texture offset (texels): faces of one material differ
    shade: float  # brightness factor (fixed lighting)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u, self.v)

    def corners(self) -> np.ndarray:
        o, a, b = self.origin, self.u * self.size_u, self.v * self.size_v
        return np.array([o, o + a, o + a + b, o + b])


@dataclass(frozen=True)
class World:
    faces: list[Face]
    hall_min: np.ndarray
    hall_max: np.ndarray
    boxes: list[tuple[np.ndarray, np.ndarray]]  # (min corner, max corner) of each box


_LIGHT = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])


def _shade(normal: np.ndarray, rng: np.random.Generator) -> float:
    """Fixed diffuse lighting from a high light, plus ambient, plus a little per-face variety."""
    lambert = max(0.0, float(normal @ _LIGHT))
    return float(np.clip(0.55 + 0.4 * lambert + rng.normal(0.0, 0.04), 0.3, 1.1))


def _tiled(
    origin: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    size_u: float,
    size_v: float,
    material: int,
    texel: float,
    rng: np.random.Generator,
    max_tile: float,
) -> list[Face]:
    """Cut a rectangle into tiles that share one continuous texture mapping."""
    nu, nv = max(1, int(np.ceil(size_u / max_tile))), max(1, int(np.ceil(size_v / max_tile)))
    du, dv = size_u / nu, size_v / nv
    off = (float(rng.uniform(0, 1024)), float(rng.uniform(0, 1024)))
    shade = _shade(np.cross(u, v), rng)
    faces = []
    for i in range(nu):
        for j in range(nv):
            o = origin + u * (i * du) + v * (j * dv)
            # keep the texture continuous across tiles: shift the offset by the tile's position
            toff = (off[0] + i * du / texel, off[1] + j * dv / texel)
            faces.append(Face(o, u, v, du, dv, material, texel, toff, shade))
    return faces


def box_faces(
    lo: np.ndarray, hi: np.ndarray, material: int, texel: float, rng: np.random.Generator, max_tile: float
) -> list[Face]:
    """The five visible faces of an axis-aligned box standing on the floor (no bottom)."""
    ex, ey, ez = np.eye(3)
    sx, sy, sz = hi - lo
    faces: list[Face] = []
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    # each face: origin, u, v with u x v pointing outwards
    specs = [
        (np.array([x0, y0, z1]), ex, ey, sx, sy),  # top, +z
        (np.array([x0, y0, z0]), ex, ez, sx, sz),  # -y side: ex x ez = -ey
        (np.array([x1, y1, z0]), -ex, ez, sx, sz),  # +y side: -ex x ez = +ey
        (np.array([x0, y1, z0]), -ey, ez, sy, sz),  # -x side: -ey x ez = -ex
        (np.array([x1, y0, z0]), ey, ez, sy, sz),  # +x side: ey x ez = +ex
    ]
    for o, u, v, a, b in specs:
        faces += _tiled(o, u, v, a, b, material, texel, rng, max_tile)
    return faces


def build_hall(
    path: np.ndarray,
    rng: np.random.Generator,
    margin: float = 4.0,
    floor_below: float = 0.6,
    ceiling_above: float = 3.0,
    n_boxes: int = 28,
    clearance: float = 0.9,
    max_tile: float = 3.0,
) -> World:
    """A closed hall around the camera path ``path`` (N, 3), with boxes kept off the path.

    Floor ``floor_below`` m under the lowest pose, ceiling ``ceiling_above`` m over the
    highest, walls ``margin`` m beyond the path's horizontal extent. Boxes and
    machines (0.4-3 m) stand on the floor wherever their ``clearance``-inflated volume
    holds no pose; tall machines line the walls.
    """
    ex, ey, ez = np.eye(3)
    pmin, pmax = path.min(axis=0), path.max(axis=0)
    lo = np.array([pmin[0] - margin, pmin[1] - margin, pmin[2] - floor_below])
    hi = np.array([pmax[0] + margin, pmax[1] + margin, pmax[2] + ceiling_above])
    size = hi - lo
    faces: list[Face] = []
    # floor (+z), ceiling (-z), four walls facing inwards
    faces += _tiled(lo, ex, ey, size[0], size[1], FLOOR, 0.004, rng, max_tile)
    faces += _tiled(np.array([lo[0], hi[1], hi[2]]), ex, -ey, size[0], size[1], CEILING, 0.008, rng, max_tile)
    faces += _tiled(np.array([lo[0], lo[1], lo[2]]), ey, ez, size[1], size[2], WALL, 0.006, rng, max_tile)  # x = lo, +x
    faces += _tiled(
        np.array([hi[0], hi[1], lo[2]]), -ey, ez, size[1], size[2], WALL, 0.006, rng, max_tile
    )  # x = hi, -x
    faces += _tiled(
        np.array([hi[0], lo[1], lo[2]]), -ex, ez, size[0], size[2], WALL, 0.006, rng, max_tile
    )  # y = lo, +y
    faces += _tiled(np.array([lo[0], hi[1], lo[2]]), ex, ez, size[0], size[2], WALL, 0.006, rng, max_tile)  # y = hi, -y

    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    sub = path[:: max(1, len(path) // 2000)]

    def free(b_lo: np.ndarray, b_hi: np.ndarray) -> bool:
        inside = np.all((sub >= b_lo - clearance) & (sub <= b_hi + clearance), axis=1)
        overlap = any(np.all(b_lo < h) and np.all(b_hi > lw) for lw, h in boxes)
        return not inside.any() and not overlap

    attempts = 0
    while len(boxes) < n_boxes and attempts < 40 * n_boxes:
        attempts += 1
        near_wall = rng.random() < 0.4
        w, d = rng.uniform(0.4, 3.0, 2)
        h = rng.uniform(0.4, min(4.0, size[2] - 0.3))
        if near_wall:  # a machine against a wall
            h = rng.uniform(1.5, min(5.0, size[2] - 0.2))
            side = rng.integers(4)
            t = rng.uniform(0.1, 0.9)
            x = lo[0] + 0.05 if side == 0 else hi[0] - w - 0.05 if side == 1 else lo[0] + t * (size[0] - w)
            y = lo[1] + 0.05 if side == 2 else hi[1] - d - 0.05 if side == 3 else lo[1] + t * (size[1] - d)
        else:
            x = rng.uniform(lo[0] + 0.3, hi[0] - w - 0.3)
            y = rng.uniform(lo[1] + 0.3, hi[1] - d - 0.3)
        b_lo = np.array([x, y, lo[2]])
        b_hi = np.array([x + w, y + d, lo[2] + h])
        if free(b_lo, b_hi):
            boxes.append((b_lo, b_hi))
            material = MACHINE if near_wall else (CRATE if rng.random() < 0.6 else CLUTTER)
            faces += box_faces(b_lo, b_hi, material, 0.003 if material != MACHINE else 0.005, rng, max_tile)
    return World(faces, lo, hi, boxes)
