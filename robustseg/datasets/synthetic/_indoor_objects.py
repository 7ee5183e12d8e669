"""Private plumbing of ``synthetic-indoor``: obstacles on the floor and where they stand.

Obstacles are built from ray-cast primitives (boxes, ellipsoids, vertical cylinders) in
metres: cardboard boxes (sometimes stacked), cabinets and shelves against a wall, tables and
chairs with thin legs, bins, potted plants, low thresholds and people (legs, hips, torso,
shoulders, arms, neck, head, hair; adults and children). Positive scenes keep the robot's
path (``|x| < PATH_HALF_WIDTH`` plus the obstacle's radius, nearer than 9 m) clear;
challenging scenes put at least one obstacle in it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robustseg.datasets.synthetic._indoor_materials import hsv, jitter

__all__ = ["PATH_HALF_WIDTH", "Obstacle", "build_obstacle", "sample_obstacles"]

PATH_HALF_WIDTH = 0.45  # metres either side of the robot's line that positive scenes keep clear


@dataclass
class Obstacle:
    """An object on the floor: its primitives and footprint."""

    kind: str
    x: float
    z: float
    radius: float
    in_path: bool
    prims: list[tuple[Any, ...]] = field(default_factory=list)


def _rot(yaw: float, lx: float, lz: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * lx + s * lz, -s * lx + c * lz


Vec3 = tuple[float, float, float]


def _solid(
    tag: str, ob: Obstacle, yaw: float, local: Vec3, size: Vec3, colour: Any, tex: float
) -> None:
    """Add a yawed solid (``"box"``: half sizes, ``"ell"``: radii) at ``local`` to ``ob``."""
    dx, dz = _rot(yaw, local[0], local[2])
    centre = np.array([ob.x + dx, local[1], ob.z + dz])
    ob.prims.append((tag, centre, np.array(size), yaw, colour, tex))


def _box(ob: Obstacle, yaw: float, local: Vec3, half: Vec3, colour: np.ndarray, tex: float) -> None:
    _solid("box", ob, yaw, local, half, colour, tex)


def _ell(
    ob: Obstacle, yaw: float, local: Vec3, radii: Vec3, colour: np.ndarray, tex: float
) -> None:
    _solid("ell", ob, yaw, local, radii, colour, tex)


def _four_legs(
    ob: Obstacle, yaw: float, at: tuple[float, float], height: float, lw: float, colour: Any
) -> None:
    """Four thin legs of ``height`` at ``(+-at[0], +-at[1])`` (a table's or a chair's)."""
    for sx in (-1, 1):
        for sz in (-1, 1):
            _box(ob, yaw, (sx * at[0], height / 2, sz * at[1]), (lw, height / 2, lw), colour, 0.0)


def _cyl(
    ob: Obstacle,
    yaw: float,
    lx: float,
    lz: float,
    r: float | tuple[float, float],
    y0: float,
    y1: float,
    colour: np.ndarray,
    tex: float,
) -> None:
    dx, dz = _rot(yaw, lx, lz)
    radii = (r, r) if isinstance(r, float | int) else r
    ob.prims.append(("cyl", ob.x + dx, ob.z + dz, radii, y0, y1, yaw, colour, tex))


def build_obstacle(
    rng: np.random.Generator, kind: str, x: float, z: float, yaw: float, in_path: bool
) -> Obstacle:
    """An obstacle of ``kind`` standing at floor point ``(x, z)``, turned by ``yaw``.

    Any kind without a builder of its own (see ``_BUILDERS``) is a person.
    """
    ob = Obstacle(kind=kind, x=x, z=z, radius=0.3, in_path=in_path)
    _BUILDERS.get(kind, _person)(rng, ob, yaw)
    return ob


def _cardboard_box(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A box (mostly cardboard-brown), sometimes with a smaller one stacked on top."""
    w, d, h = rng.uniform(0.25, 0.8), rng.uniform(0.25, 0.7), rng.uniform(0.2, 0.9)
    colour = hsv(rng.uniform(0.06, 0.11), rng.uniform(0.35, 0.6), rng.uniform(0.45, 0.8))
    if rng.random() < 0.35:
        colour = hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.8), rng.uniform(0.2, 0.9))
    _box(ob, yaw, (0, h / 2, 0), (w / 2, h / 2, d / 2), colour, 0.06)
    if rng.random() < 0.3:  # a second box stacked on top
        w2, h2 = w * rng.uniform(0.5, 0.9), rng.uniform(0.15, 0.5)
        _box(
            ob,
            yaw + rng.uniform(-0.3, 0.3),
            (0, h + h2 / 2, 0),
            (w2 / 2, h2 / 2, w2 / 2),
            jitter(rng, colour, 0.15),
            0.06,
        )
    ob.radius = 0.5 * math.hypot(w, d)


def _table(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A table: a thin top on four thin legs (the floor between them stays visible)."""
    w, d, h = rng.uniform(0.7, 1.5), rng.uniform(0.5, 0.9), rng.uniform(0.68, 0.78)
    top = hsv(rng.uniform(0.05, 0.12), rng.uniform(0.1, 0.6), rng.uniform(0.3, 0.95))
    legs = np.full(3, rng.uniform(0.08, 0.7))
    _box(ob, yaw, (0, h - 0.02, 0), (w / 2, 0.02, d / 2), top, 0.04)
    lw = rng.uniform(0.02, 0.035)
    _four_legs(ob, yaw, (w / 2 - 0.06, d / 2 - 0.06), h - 0.04, lw, legs)
    ob.radius = 0.5 * math.hypot(w, d)


def _chair(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A chair: seat, backrest and four thin legs."""
    s, h = rng.uniform(0.38, 0.48), rng.uniform(0.42, 0.48)
    colour = hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.8), rng.uniform(0.15, 0.85))
    legs = np.full(3, rng.uniform(0.05, 0.6))
    _box(ob, yaw, (0, h, 0), (s / 2, 0.025, s / 2), colour, 0.03)
    _box(ob, yaw, (0, h + 0.24, s / 2 - 0.02), (s / 2, 0.2, 0.02), colour, 0.03)
    lw = rng.uniform(0.012, 0.022)
    _four_legs(ob, yaw, (s / 2 - 0.03, s / 2 - 0.03), h - 0.025, lw, legs)
    ob.radius = 0.5 * s * 1.4


def _bin(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A round waste bin."""
    r, h = rng.uniform(0.12, 0.25), rng.uniform(0.35, 0.8)
    colour = hsv(rng.uniform(0, 1), rng.uniform(0, 0.8), rng.uniform(0.1, 0.8))
    _cyl(ob, yaw, 0, 0, r, 0.0, h, colour, 0.02)
    ob.radius = r


def _plant(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A potted plant: a round pot under an ellipsoid of leaves."""
    r, h = rng.uniform(0.12, 0.22), rng.uniform(0.25, 0.45)
    pot = hsv(rng.uniform(0.0, 0.1), rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7))
    leaves = hsv(rng.uniform(0.22, 0.4), rng.uniform(0.4, 0.8), rng.uniform(0.2, 0.6))
    fr = rng.uniform(0.25, 0.45)
    _cyl(ob, yaw, 0, 0, r, 0.0, h, pot, 0.03)
    _ell(ob, yaw, (0, h + fr * 0.9, 0), (fr, fr * rng.uniform(0.9, 1.6), fr), leaves, 0.35)
    ob.radius = fr


def _threshold(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A low obstacle: a step, cable cover or fallen board."""
    w, d, h = rng.uniform(0.5, 1.5), rng.uniform(0.1, 0.4), rng.uniform(0.04, 0.14)
    colour = hsv(rng.uniform(0, 1), rng.uniform(0, 0.7), rng.uniform(0.05, 0.9))
    _box(ob, yaw, (0, h / 2, 0), (w / 2, h / 2, d / 2), colour, 0.05)
    ob.radius = 0.5 * math.hypot(w, d)


_SKIN_TONES = [
    (0.95, 0.8, 0.69),
    (0.87, 0.68, 0.54),
    (0.72, 0.52, 0.38),
    (0.55, 0.37, 0.25),
    (0.36, 0.23, 0.15),
]


def _person(rng: np.random.Generator, ob: Obstacle, yaw: float) -> None:
    """A standing person (adult or child, mid-stride): legs, hips, torso, arms, neck, head."""
    height = rng.uniform(1.5, 1.92) if rng.random() < 0.85 else rng.uniform(1.05, 1.4)
    k = height / 1.75
    skin = jitter(rng, np.array(_SKIN_TONES[rng.integers(5)]), 0.05)
    hair = hsv(rng.uniform(0.03, 0.1), rng.uniform(0.2, 0.7), rng.uniform(0.05, 0.7))
    shirt = hsv(rng.uniform(0, 1), rng.uniform(0, 0.9), rng.uniform(0.1, 0.95))
    pants = hsv(
        rng.uniform(0.55, 0.7) if rng.random() < 0.5 else rng.uniform(0, 1),
        rng.uniform(0, 0.6),
        rng.uniform(0.08, 0.55),
    )
    stride = rng.uniform(-0.12, 0.12)
    for side in (-1, 1):
        _cyl(ob, yaw, side * 0.09 * k, side * stride * k, 0.065 * k, 0.0, 0.86 * k, pants, 0.04)
        _cyl(
            ob,
            yaw,
            side * 0.245 * k,
            -side * stride * 0.6 * k,
            0.045 * k,
            0.78 * k,
            1.38 * k,
            shirt,
            0.04,
        )
    _cyl(ob, yaw, 0, 0, (0.165 * k, 0.1 * k), 0.8 * k, 0.98 * k, pants, 0.04)
    _cyl(ob, yaw, 0, 0, (0.19 * k, 0.11 * k), 0.98 * k, 1.38 * k, shirt, 0.05)
    _ell(ob, yaw, (0, 1.38 * k, 0), (0.215 * k, 0.07 * k, 0.11 * k), shirt, 0.05)
    _cyl(ob, yaw, 0, 0, 0.045 * k, 1.4 * k, 1.53 * k, skin, 0.02)
    _ell(ob, yaw, (0, 1.62 * k, 0), (0.085 * k, 0.115 * k, 0.1 * k), skin, 0.02)
    _ell(ob, yaw, (0, 1.665 * k, 0.018 * k), (0.092 * k, 0.09 * k, 0.1 * k), hair, 0.08)
    ob.radius = 0.3 * k


#: What :func:`build_obstacle` builds per kind (cabinets stand against a wall: ``_wall_cabinet``).
_BUILDERS: dict[str, Callable[[np.random.Generator, Obstacle, float], None]] = {
    "box": _cardboard_box,
    "table": _table,
    "chair": _chair,
    "bin": _bin,
    "plant": _plant,
    "threshold": _threshold,
    "person": _person,
}

_KINDS = ["box", "cabinet", "table", "chair", "bin", "plant", "threshold", "person"]
_KIND_P_CHALLENGING = [0.2, 0.06, 0.14, 0.18, 0.1, 0.08, 0.06, 0.18]
_KIND_P_POSITIVE = [0.25, 0.2, 0.1, 0.15, 0.12, 0.13, 0.0, 0.05]


def sample_obstacles(
    rng: np.random.Generator, challenging: bool, left: float, right: float, depth: float
) -> list[Obstacle]:
    """Obstacles for a floor from ``x = left`` to ``right`` and up to ``z = depth``.

    Positive scenes: 0-3 obstacles, none in the path. Challenging scenes: 2-6 obstacles
    plus 0-3 people, at least one obstacle in the path at 1.2-6.5 m; non-overlapping.
    """
    obstacles: list[Obstacle] = []
    z_max = min(depth - 0.6, 14.0)
    kinds, must_block = _obstacle_kinds(rng, challenging)
    for kind in kinds:
        yaw = float(rng.uniform(-math.pi, math.pi))
        for _attempt in range(12):
            placed = _place_obstacle(rng, kind, yaw, challenging, must_block, left, right, z_max)
            if placed is None:
                continue
            ob, block = placed
            if all(
                math.hypot(ob.x - o.x, ob.z - o.z) > ob.radius + o.radius + 0.05 for o in obstacles
            ):
                obstacles.append(ob)
                if block:
                    must_block = False
                break
    return obstacles


def _obstacle_kinds(rng: np.random.Generator, challenging: bool) -> tuple[list[str], bool]:
    """The kinds to place, in order, and whether one of them must still block the path."""
    if challenging:
        count = int(rng.integers(2, 7))
        n_people = int(rng.choice([0, 1, 2, 3], p=[0.2, 0.4, 0.3, 0.1]))
        kinds = [
            str(
                rng.choice(
                    _KINDS[:-1],
                    p=np.array(_KIND_P_CHALLENGING[:-1]) / sum(_KIND_P_CHALLENGING[:-1]),
                )
            )
            for _ in range(count)
        ]
        kinds += ["person"] * n_people
        rng.shuffle(kinds)
        return kinds, True
    count = int(rng.choice([0, 1, 2, 3], p=[0.3, 0.35, 0.2, 0.15]))
    return [str(rng.choice(_KINDS, p=_KIND_P_POSITIVE)) for _ in range(count)], False


def _place_obstacle(
    rng: np.random.Generator,
    kind: str,
    yaw: float,
    challenging: bool,
    must_block: bool,
    left: float,
    right: float,
    z_max: float,
) -> tuple[Obstacle, bool] | None:
    """One try at a ``kind``: ``(obstacle, whether it was put in the path)``; None: try again.

    Positive scenes reject an obstacle that ends up in the path.
    """
    block = must_block or (challenging and rng.random() < (0.6 if kind == "person" else 0.35))
    z = float(rng.uniform(1.2, min(6.5, z_max)) if block else rng.uniform(1.0, max(1.1, z_max)))
    if kind == "cabinet":
        ob = _wall_cabinet(rng, left if rng.random() < 0.5 else right, z)
    elif block:
        x = float(rng.uniform(-0.35, 0.35))
        ob = build_obstacle(rng, kind, x, z, yaw, True)
    else:
        built = build_obstacle(rng, kind, 0.0, z, yaw, False)
        beside = _beside_path(rng, built, challenging, left, right, z_max)
        if beside is None:
            return None
        ob = beside
    if abs(ob.x) < PATH_HALF_WIDTH + ob.radius and ob.z < 9.0:
        ob.in_path = True
    if not challenging and ob.in_path:
        return None
    return ob, block


def _beside_path(
    rng: np.random.Generator,
    ob: Obstacle,
    challenging: bool,
    left: float,
    right: float,
    z_max: float,
) -> Obstacle | None:
    """``ob`` (built at ``x = 0``) moved to a random x between the walls; None: no room.

    Positive scenes pick x out of the path when the floor is wide enough.
    """
    lo, hi = left + ob.radius + 0.05, right - ob.radius - 0.05
    if hi <= lo:
        return None
    if challenging:
        x = float(rng.uniform(lo, hi))
    else:
        clear = PATH_HALF_WIDTH + ob.radius
        bands = [(lo, min(hi, -clear)), (max(lo, clear), hi)]
        bands = [b for b in bands if b[1] > b[0]]
        if not bands:
            if z_max < 9.0:
                return None
            # A farther z (past the path's 9 m) is drawn but never used: ``ob`` keeps its z.
            # The draw stays, as the scenes depend on the draw order.
            rng.uniform(9.0, z_max)
            bands = [(lo, hi)]
        b0, b1 = bands[int(rng.integers(len(bands)))]
        x = float(rng.uniform(b0, b1))
    return _shift(ob, x)


def _wall_cabinet(rng: np.random.Generator, wall_x: float, z: float) -> Obstacle:
    """A cabinet or shelf standing with its back against the wall at ``x = wall_x``."""
    w, d, h = rng.uniform(0.5, 1.4), rng.uniform(0.3, 0.5), rng.uniform(0.8, 2.0)
    x = wall_x + (d / 2 + 0.01 if wall_x < 0 else -d / 2 - 0.01)
    ob = Obstacle("cabinet", x, z, radius=0.5 * math.hypot(w, d), in_path=False)
    colour = hsv(rng.uniform(0, 1), rng.uniform(0, 0.4), rng.uniform(0.2, 0.9))
    _box(ob, 0.0, (0, h / 2, 0), (d / 2, h / 2, w / 2), colour, 0.03)
    if rng.random() < 0.5:  # shelves: dark horizontal gaps on the front face
        front = x + (d / 2 if wall_x < 0 else -d / 2)
        for k in range(1, int(h / 0.4)):
            ob.prims.append(
                ("box", np.array([front, k * 0.4, z]), np.array([0.012, 0.015, w / 2 - 0.02]),
                 0.0, colour * 0.4, 0.0)
            )  # fmt: skip
    return ob


def _shift(ob: Obstacle, x: float) -> Obstacle:
    dx = x - ob.x
    prims: list[tuple[Any, ...]] = []
    for prim in ob.prims:
        if prim[0] == "cyl":
            prims.append((prim[0], prim[1] + dx, *prim[2:]))
        else:
            centre = prim[1].copy()
            centre[0] += dx
            prims.append((prim[0], centre, *prim[2:]))
    return Obstacle(ob.kind, x, ob.z, ob.radius, ob.in_path, prims)
