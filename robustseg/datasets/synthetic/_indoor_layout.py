"""Private plumbing of ``synthetic-indoor``: sampling one indoor scene (what, not how it looks).

A scene is a corridor or a room: floor, ceiling, back and front walls, two side walls (each
sometimes with an open doorway into a recess, and with closed doors), sometimes a door and a
window on the back wall, ceiling lamps, rugs and floor lines, obstacles (from
:mod:`robustseg.datasets.synthetic._indoor_objects`), the robot's camera and the look
(lighting, fog, exposure, noise, blur). :func:`sample_scene` draws it all, in a fixed order,
from the ``numpy.random.Generator`` passed in; the helpers below each draw one part of it, so
the order in which they are called is the order of the draws (and a scene is a function of
the generator's state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from robustseg.datasets.synthetic._indoor_materials import (
    FloorMaterial,
    WallMaterial,
    floor_material,
    hsv,
    jitter,
    wall_material,
)
from robustseg.datasets.synthetic._indoor_objects import Obstacle, sample_obstacles

__all__ = ["CEILING", "FLOOR", "OBSTACLE", "WALL", "Door", "Quad", "Scene", "sample_scene"]

FLOOR, WALL, CEILING, OBSTACLE = 0, 1, 2, 3
_Z_BACK = -1.0  # the wall behind the camera (which is at z = 0, looking towards +z)


@dataclass
class Quad:
    """An axis-aligned scene rectangle (see ``_raycast.hit_quad``) and how to colour it."""

    axis: int
    offset: float
    bounds: tuple[tuple[float, float], tuple[float, float]]
    normal: tuple[float, float, float]
    kind: int
    material: str  # "floor", "wall", "recess", "ceiling"
    along: int = 2  # for walls: the in-plane horizontal axis used as texture ``u``


@dataclass
class Door:
    """A closed door painted on a wall: the wall's axis/offset, range along it, height."""

    axis: int
    offset: float
    u0: float
    u1: float
    height: float
    colour: np.ndarray


@dataclass
class Scene:
    """Everything the renderer needs."""

    layout: str
    challenging: bool
    camera: dict[str, Any]
    quads: list[Quad]
    doors: list[Door]
    lights: list[tuple[np.ndarray, float]]
    lamps: list[tuple[float, float, float, float]]  # x, z, half-x, half-z of ceiling lamps
    windows: list[tuple[float, float, float, float]]  # x0, x1, y0, y1 on the back wall
    floor: FloorMaterial
    wall: WallMaterial
    recess_wall: WallMaterial
    ceiling: np.ndarray
    rugs: list[tuple[float, float, float, float, FloorMaterial]]
    lines: list[tuple[float, float, np.ndarray]]
    obstacles: list[Obstacle]
    left: float
    right: float
    depth: float
    ceiling_h: float
    look: dict[str, Any]


def sample_scene(rng: np.random.Generator, challenging: bool) -> Scene:
    """Sample a whole scene; ``challenging`` puts obstacles in the robot's path."""
    layout, width, depth, ceil_h = _room_shape(rng)
    cam_x = rng.uniform(-0.25, 0.25) * (width - 1.0)
    left, right = -(width / 2 + cam_x), width / 2 - cam_x  # the camera is at x = 0

    floor = floor_material(rng)
    wall = wall_material(rng, floor)
    recess_wall = wall_material(rng, floor) if rng.random() < 0.5 else wall
    ceiling = hsv(rng.uniform(0, 1), rng.uniform(0, 0.1), rng.uniform(0.7, 0.95))

    quads = _room_quads(left, right, depth, ceil_h)
    doors: list[Door] = []
    for side, x_wall in ((-1, left), (1, right)):
        wall_quads, wall_doors = _side_wall(rng, side, x_wall, depth, ceil_h)
        quads += wall_quads
        doors += wall_doors
    doors += _back_door(rng, left, right, depth)
    windows = _window(rng, layout, left, right)
    lights, lamps = _ceiling_lights(rng, layout, left, right, depth, ceil_h)
    rugs = _rug(rng, left, right, depth)
    lines = _floor_lines(rng, width, cam_x)
    obstacles = sample_obstacles(rng, challenging, left, right, depth)
    camera = _camera(rng, layout)
    look = _look(rng)
    return Scene(
        layout=layout, challenging=challenging, camera=camera, quads=quads, doors=doors,
        lights=lights, lamps=lamps, windows=windows, floor=floor, wall=wall,
        recess_wall=recess_wall, ceiling=ceiling, rugs=rugs, lines=lines, obstacles=obstacles,
        left=left, right=right, depth=depth, ceiling_h=ceil_h, look=look,
    )  # fmt: skip


def _room_shape(rng: np.random.Generator) -> tuple[str, float, float, float]:
    """``(layout, width, depth, ceiling height)``: a long narrow corridor or a wider room."""
    layout = "corridor" if rng.random() < 0.6 else "room"
    if layout == "corridor":
        width, depth, ceil_h = rng.uniform(1.6, 3.4), rng.uniform(8.0, 40.0), rng.uniform(2.4, 3.2)
    else:
        width, depth, ceil_h = rng.uniform(3.5, 8.0), rng.uniform(4.0, 11.0), rng.uniform(2.5, 3.5)
    return layout, width, depth, ceil_h


def _room_quads(left: float, right: float, depth: float, ceil_h: float) -> list[Quad]:
    """Floor, ceiling, the far wall and the wall behind the camera (no randomness)."""
    return [
        Quad(1, 0.0, ((left, right), (_Z_BACK, depth)), (0, 1, 0), FLOOR, "floor"),
        Quad(1, ceil_h, ((left, right), (_Z_BACK, depth)), (0, -1, 0), CEILING, "ceiling"),
        Quad(2, depth, ((left, right), (0.0, ceil_h)), (0, 0, -1), WALL, "wall", along=0),
        Quad(2, _Z_BACK, ((left, right), (0.0, ceil_h)), (0, 0, 1), WALL, "wall", along=0),
    ]


def _side_wall(
    rng: np.random.Generator, side: int, x_wall: float, depth: float, ceil_h: float
) -> tuple[list[Quad], list[Door]]:
    """The side wall at ``x = x_wall`` (``side`` -1: left, 1: right): quads and closed doors.

    Sometimes an open doorway into a recess is cut into it; the wall's quads run around the
    cut, and closed doors keep clear of it.
    """
    normal = (float(-side), 0.0, 0.0)
    quads: list[Quad] = []
    cuts: list[tuple[float, float, float]] = []  # (z0, z1, height) of doorways
    if rng.random() < 0.35 and depth > 5.0:
        cut, recess = _doorway(rng, side, x_wall, depth, ceil_h)
        cuts.append(cut)
        quads += recess
    start = _Z_BACK
    for z0, z1, _ in cuts:
        quads.append(Quad(0, x_wall, ((0.0, ceil_h), (start, z0)), normal, WALL, "wall"))
        start = z1
    quads.append(Quad(0, x_wall, ((0.0, ceil_h), (start, depth)), normal, WALL, "wall"))
    return quads, _side_doors(rng, x_wall, depth, cuts)


def _doorway(
    rng: np.random.Generator, side: int, x_wall: float, depth: float, ceil_h: float
) -> tuple[tuple[float, float, float], list[Quad]]:
    """An open doorway in a side wall: its ``(z0, z1, height)`` and the recess behind it."""
    normal = (float(-side), 0.0, 0.0)
    z0 = rng.uniform(1.5, depth - 2.5)
    wo = rng.uniform(0.9, 2.4)
    ho = ceil_h if rng.random() < 0.5 else rng.uniform(2.0, 2.2)
    rd = rng.uniform(0.8, 5.0)
    x_far = x_wall + side * rd
    xs = (min(x_wall, x_far), max(x_wall, x_far))
    quads = [
        Quad(1, 0.0, (xs, (z0, z0 + wo)), (0, 1, 0), FLOOR, "floor"),
        Quad(1, ho, (xs, (z0, z0 + wo)), (0, -1, 0), CEILING, "ceiling"),
        Quad(2, z0, (xs, (0.0, ho)), (0, 0, 1), WALL, "recess", along=0),
        Quad(2, z0 + wo, (xs, (0.0, ho)), (0, 0, -1), WALL, "recess", along=0),
        Quad(0, x_far, ((0.0, ho), (z0, z0 + wo)), normal, WALL, "recess"),
    ]
    if ho < ceil_h:  # the wall above a doorway lower than the ceiling
        quads.append(Quad(0, x_wall, ((ho, ceil_h), (z0, z0 + wo)), normal, WALL, "wall"))
    return (z0, z0 + wo, ho), quads


def _side_doors(
    rng: np.random.Generator, x_wall: float, depth: float, cuts: list[tuple[float, float, float]]
) -> list[Door]:
    """0-3 closed doors of one colour family on a side wall, none near a doorway in ``cuts``."""
    doors: list[Door] = []
    door_colour = hsv(rng.uniform(0, 1), rng.uniform(0, 0.6), rng.uniform(0.15, 0.9))
    for _ in range(int(rng.integers(0, 4))):
        u0 = rng.uniform(0.5, max(0.6, depth - 1.5))
        if any(u0 - 1.2 < c1 and u0 + 1.2 > c0 for c0, c1, _ in cuts):
            continue
        doors.append(
            Door(
                0,
                x_wall,
                u0,
                u0 + rng.uniform(0.8, 1.0),
                rng.uniform(2.0, 2.15),
                jitter(rng, door_colour, 0.1),
            )
        )
    return doors


def _back_door(rng: np.random.Generator, left: float, right: float, depth: float) -> list[Door]:
    """Sometimes a closed door on the far wall."""
    if rng.random() < 0.3:
        u0 = rng.uniform(left + 0.2, max(left + 0.3, right - 1.2))
        return [
            Door(
                2,
                depth,
                u0,
                u0 + rng.uniform(0.8, 1.0),
                2.05,
                hsv(rng.uniform(0, 1), rng.uniform(0, 0.6), rng.uniform(0.15, 0.9)),
            )
        ]
    return []


def _window(
    rng: np.random.Generator, layout: str, left: float, right: float
) -> list[tuple[float, float, float, float]]:
    """Sometimes (rooms only) a window on the far wall: ``[(x0, x1, y0, y1)]``."""
    windows: list[tuple[float, float, float, float]] = []
    if layout == "room" and rng.random() < 0.35:
        x0 = rng.uniform(left + 0.3, max(left + 0.4, right - 1.8))
        windows.append(
            (x0, x0 + rng.uniform(0.8, 1.6), rng.uniform(0.8, 1.1), rng.uniform(1.8, 2.3))
        )
    return windows


def _ceiling_lights(
    rng: np.random.Generator, layout: str, left: float, right: float, depth: float, ceil_h: float
) -> tuple[list[tuple[np.ndarray, float]], list[tuple[float, float, float, float]]]:
    """Evenly spaced ceiling lamps (one row in corridors, two in rooms): lights and lamps."""
    spacing = rng.uniform(2.5, 5.0)
    rows = [0.0] if layout == "corridor" else [left / 2, right / 2]
    lights: list[tuple[np.ndarray, float]] = []
    lamps: list[tuple[float, float, float, float]] = []
    z = rng.uniform(0.3, 2.5)
    power = rng.uniform(0.6, 1.4)
    lamp_hx, lamp_hz = rng.uniform(0.1, 0.35), rng.uniform(0.1, 0.7)
    while z < depth - 0.3 and len(lights) < 8:
        for row in rows:
            lights.append((np.array([row, ceil_h - 0.05, z]), power * rng.uniform(0.8, 1.2)))
            lamps.append((row, z, lamp_hx, lamp_hz))
        z += spacing
    return lights, lamps


def _rug(
    rng: np.random.Generator, left: float, right: float, depth: float
) -> list[tuple[float, float, float, float, FloorMaterial]]:
    """Sometimes a rug on the floor: ``[(x0, x1, z0, z1, material)]``."""
    rugs: list[tuple[float, float, float, float, FloorMaterial]] = []
    if rng.random() < 0.25:
        rx0 = rng.uniform(left, right - 0.8)
        rz0 = rng.uniform(0.5, max(0.6, depth - 3.0))
        rugs.append(
            (
                rx0,
                rx0 + rng.uniform(0.8, 2.5),
                rz0,
                rz0 + rng.uniform(1.0, 3.0),
                floor_material(rng),
            )
        )
    return rugs


def _floor_lines(
    rng: np.random.Generator, width: float, cam_x: float
) -> list[tuple[float, float, np.ndarray]]:
    """Sometimes two painted lines along the floor: ``[(x, line width, colour)]``."""
    lines: list[tuple[float, float, np.ndarray]] = []
    if rng.random() < 0.15:
        colour = (
            hsv(rng.uniform(0.1, 0.17), rng.uniform(0.6, 1), rng.uniform(0.7, 1.0))
            if rng.random() < 0.5
            else np.full(3, 0.9)
        )
        gap = rng.uniform(0.3, 0.45) * width
        lines += [
            (-gap - cam_x, rng.uniform(0.04, 0.1), colour),
            (gap - cam_x, rng.uniform(0.04, 0.1), colour),
        ]
    return lines


def _camera(rng: np.random.Generator, layout: str) -> dict[str, Any]:
    """The robot's camera: height, field of view, pitch, yaw, principal point offset."""
    return {
        "position": (0.0, float(rng.uniform(0.35, 1.3)), 0.0),
        "hfov": math.radians(rng.uniform(55.0, 90.0)),
        "pitch": float(rng.uniform(0.0, 0.35)),
        "yaw": float(rng.uniform(-0.2, 0.2) if layout == "corridor" else rng.uniform(-0.35, 0.35)),
        "principal": (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3))),
    }


def _look(rng: np.random.Generator) -> dict[str, Any]:
    """Lighting and camera effects: ambient, falloff, fog, exposure, cast, noise, blur."""
    return {
        "ambient": float(rng.uniform(0.2, 0.5)),
        "falloff": float(rng.uniform(1.5, 3.5)),
        "fog": float(rng.uniform(12.0, 60.0)),
        "fog_colour": float(rng.uniform(0.0, 0.3)),
        "exposure": float(rng.uniform(0.38, 0.58)),
        "cast": rng.uniform(0.88, 1.12, size=3),
        "vignette": float(rng.uniform(0.0, 0.45)),
        "gradient": (float(rng.uniform(-0.25, 0.25)), float(rng.uniform(-0.2, 0.2))),
        "noise": float(rng.uniform(0.003, 0.03)),
        "blur": str(rng.choice(["none", "soft", "gauss", "motion"], p=[0.4, 0.3, 0.2, 0.1])),
        "noise_seed": int(rng.integers(2**31)),
    }
