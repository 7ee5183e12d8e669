"""Private plumbing of ``synthetic-indoor``: sampling and rendering one indoor scene.

A scene is a corridor or a room seen by a robot's camera: floor, side walls (with closed
doors, open doorways into recesses, baseboards), ceiling with lamps, a back wall (sometimes a
window), and obstacles standing on the floor (boxes, cabinets, tables and chairs with thin
legs, bins, plants, low thresholds, people). Everything is ray cast in 3-D with
:mod:`robustseg.datasets.synthetic._raycast`, so perspective, scale and occlusion are exact;
the free-space mask is "the nearest surface is the floor". Appearance: procedural floor textures
(tiles, wood planks, carpet, linoleum, checkerboard), wall paint / wainscot / panels /
bricks, point-light shading with falloff, specular floor highlights, contact shadows,
corner occlusion, fog, exposure, colour cast, vignetting, sensor noise and occasional blur.

Materials live in :mod:`robustseg.datasets.synthetic._indoor_materials`, obstacles in
:mod:`robustseg.datasets.synthetic._indoor_objects`. Everything random comes from the
``numpy.random.Generator`` passed in.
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
    sample_noise,
    wall_material,
)
from robustseg.datasets.synthetic._indoor_objects import Obstacle, sample_obstacles
from robustseg.datasets.synthetic._raycast import (
    Camera,
    Frame,
    hit_box,
    hit_cylinder,
    hit_ellipsoid,
    hit_quad,
)

__all__ = ["CEILING", "FLOOR", "OBSTACLE", "WALL", "SceneInfo", "render_indoor_scene"]

FLOOR, WALL, CEILING, OBSTACLE = 0, 1, 2, 3


# ----------------------------------------------------------------------------- scene
@dataclass
class Quad:
    """An axis-aligned scene rectangle (see :func:`hit_quad`) and how to colour it."""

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
class SceneInfo:
    """What a rendered scene contains (for tests and inspection).

    Attributes:
        layout: ``"corridor"`` or ``"room"``.
        challenging: whether it was sampled as a challenging scene.
        obstacles: the kinds of the obstacles, e.g. ``["person", "chair"]``.
        in_path: how many obstacles stand in the robot's path.
        floor: the floor material's kind.
        wall: the wall material's kind.
    """

    layout: str
    challenging: bool
    obstacles: list[str]
    in_path: int
    floor: str
    wall: str


@dataclass
class Scene:
    """Everything :func:`_render` needs."""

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


def _sample_scene(rng: np.random.Generator, challenging: bool) -> Scene:
    layout = "corridor" if rng.random() < 0.6 else "room"
    if layout == "corridor":
        width, depth, ceil_h = rng.uniform(1.6, 3.4), rng.uniform(8.0, 40.0), rng.uniform(2.4, 3.2)
    else:
        width, depth, ceil_h = rng.uniform(3.5, 8.0), rng.uniform(4.0, 11.0), rng.uniform(2.5, 3.5)
    cam_x = rng.uniform(-0.25, 0.25) * (width - 1.0)
    left, right = -(width / 2 + cam_x), width / 2 - cam_x  # the camera is at x = 0
    z_back = -1.0

    floor = floor_material(rng)
    wall = wall_material(rng, floor)
    recess_wall = wall_material(rng, floor) if rng.random() < 0.5 else wall
    ceiling = hsv(rng.uniform(0, 1), rng.uniform(0, 0.1), rng.uniform(0.7, 0.95))

    quads: list[Quad] = [
        Quad(1, 0.0, ((left, right), (z_back, depth)), (0, 1, 0), FLOOR, "floor"),
        Quad(1, ceil_h, ((left, right), (z_back, depth)), (0, -1, 0), CEILING, "ceiling"),
        Quad(2, depth, ((left, right), (0.0, ceil_h)), (0, 0, -1), WALL, "wall", along=0),
        Quad(2, z_back, ((left, right), (0.0, ceil_h)), (0, 0, 1), WALL, "wall", along=0),
    ]
    doors: list[Door] = []
    for side, x_wall in ((-1, left), (1, right)):
        normal = (float(-side), 0.0, 0.0)
        cuts: list[tuple[float, float, float]] = []
        if rng.random() < 0.35 and depth > 5.0:
            z0 = rng.uniform(1.5, depth - 2.5)
            wo = rng.uniform(0.9, 2.4)
            ho = ceil_h if rng.random() < 0.5 else rng.uniform(2.0, 2.2)
            cuts.append((z0, z0 + wo, ho))
            rd = rng.uniform(0.8, 5.0)
            x_far = x_wall + side * rd
            xs = (min(x_wall, x_far), max(x_wall, x_far))
            quads += [
                Quad(1, 0.0, (xs, (z0, z0 + wo)), (0, 1, 0), FLOOR, "floor"),
                Quad(1, ho, (xs, (z0, z0 + wo)), (0, -1, 0), CEILING, "ceiling"),
                Quad(2, z0, (xs, (0.0, ho)), (0, 0, 1), WALL, "recess", along=0),
                Quad(2, z0 + wo, (xs, (0.0, ho)), (0, 0, -1), WALL, "recess", along=0),
                Quad(0, x_far, ((0.0, ho), (z0, z0 + wo)), normal, WALL, "recess"),
            ]
            if ho < ceil_h:
                quads.append(Quad(0, x_wall, ((ho, ceil_h), (z0, z0 + wo)), normal, WALL, "wall"))
        start = z_back
        for z0, z1, _ in cuts:
            quads.append(Quad(0, x_wall, ((0.0, ceil_h), (start, z0)), normal, WALL, "wall"))
            start = z1
        quads.append(Quad(0, x_wall, ((0.0, ceil_h), (start, depth)), normal, WALL, "wall"))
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
    if rng.random() < 0.3:
        u0 = rng.uniform(left + 0.2, max(left + 0.3, right - 1.2))
        doors.append(
            Door(
                2,
                depth,
                u0,
                u0 + rng.uniform(0.8, 1.0),
                2.05,
                hsv(rng.uniform(0, 1), rng.uniform(0, 0.6), rng.uniform(0.15, 0.9)),
            )
        )
    windows: list[tuple[float, float, float, float]] = []
    if layout == "room" and rng.random() < 0.35:
        x0 = rng.uniform(left + 0.3, max(left + 0.4, right - 1.8))
        windows.append(
            (x0, x0 + rng.uniform(0.8, 1.6), rng.uniform(0.8, 1.1), rng.uniform(1.8, 2.3))
        )

    # Lights along the ceiling.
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

    obstacles = sample_obstacles(rng, challenging, left, right, depth)
    camera = {
        "position": (0.0, float(rng.uniform(0.35, 1.3)), 0.0),
        "hfov": math.radians(rng.uniform(55.0, 90.0)),
        "pitch": float(rng.uniform(0.0, 0.35)),
        "yaw": float(rng.uniform(-0.2, 0.2) if layout == "corridor" else rng.uniform(-0.35, 0.35)),
        "principal": (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3))),
    }
    look = {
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
    return Scene(
        layout=layout, challenging=challenging, camera=camera, quads=quads, doors=doors,
        lights=lights, lamps=lamps, windows=windows, floor=floor, wall=wall,
        recess_wall=recess_wall, ceiling=ceiling, rugs=rugs, lines=lines, obstacles=obstacles,
        left=left, right=right, depth=depth, ceiling_h=ceil_h, look=look,
    )  # fmt: skip


# ----------------------------------------------------------------------------- rendering
def _quad_albedo(scene: Scene, quad: Quad, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo ``[N, 3]`` and emission ``[N]`` of the quad's pixels at points ``p [N, 3]``."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    emit = np.zeros(len(p), dtype=np.float32)
    if quad.material == "floor":
        col = scene.floor.albedo(x, z)
        for rx0, rx1, rz0, rz1, rug in scene.rugs:
            on = (x >= rx0) & (x <= rx1) & (z >= rz0) & (z <= rz1)
            if on.any():
                col[on] = rug.albedo(x[on], z[on])
        for lx, lw, colour in scene.lines:
            col[np.abs(x - lx) < lw / 2] = colour
        return col, emit
    if quad.material == "ceiling":
        col = np.broadcast_to(scene.ceiling, (len(p), 3)).astype(np.float32).copy()
        for lx, lz, hx, hz in scene.lamps:
            on = (np.abs(x - lx) < hx) & (np.abs(z - lz) < hz)
            col[on] = 1.0
            emit[on] = 2.5
        return col, emit
    material = scene.recess_wall if quad.material == "recess" else scene.wall
    u = p[:, quad.along]
    col = material.albedo(u, y)
    for door in scene.doors:
        if door.axis != quad.axis or abs(door.offset - quad.offset) > 1e-6:
            continue
        on = (u >= door.u0) & (u <= door.u1) & (y <= door.height)
        frame = on & ((u - door.u0 < 0.05) | (door.u1 - u < 0.05) | (door.height - y < 0.05))
        col[on] = door.colour
        col[frame] = door.colour * 0.6
        knob = on & (np.abs(u - (door.u1 - 0.1)) < 0.03) & (np.abs(y - 1.0) < 0.03)
        col[knob] = 0.8
    if quad.axis == 2 and quad.offset == scene.depth:
        for x0, x1, y0, y1 in scene.windows:
            on = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
            col[on] = np.array([0.85, 0.92, 1.0])
            emit[on] = 1.8
    return col, emit


def _blur(img: np.ndarray, kernel: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    r = len(kernel) // 2
    out = img
    for axis in axes:
        pad = [(0, 0)] * img.ndim
        pad[axis] = (r, r)
        padded = np.pad(out, pad, mode="edge")
        n = out.shape[axis]
        acc = np.zeros_like(out)
        for k, w in enumerate(kernel):
            acc += w * np.take(padded, np.arange(k, k + n), axis=axis)
        out = acc
    return out


def _render(scene: Scene, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    cam = Camera(height, width, **scene.camera)
    frame = Frame.empty(height, width)
    surface = np.full((height, width), -1, dtype=np.int16)
    for i, quad in enumerate(scene.quads):
        t = hit_quad(cam, quad.axis, quad.offset, quad.bounds)
        closer = t < frame.depth
        frame.depth[closer] = t[closer]
        surface[closer] = i
    dx, dy, dz = cam.rays()
    o = cam.origin.astype(np.float32)
    for i, quad in enumerate(scene.quads):
        sel = surface == i
        if not sel.any():
            continue
        t = frame.depth[sel]
        p = np.stack([o[0] + t * dx[sel], o[1] + t * dy[sel], o[2] + t * dz[sel]], axis=1)
        col, emit = _quad_albedo(scene, quad, p)
        frame.albedo[sel] = col
        frame.emissive[sel] = emit
        frame.normal[sel] = quad.normal
        frame.kind[sel] = quad.kind

    for index, ob in enumerate(scene.obstacles):
        for prim in ob.prims:
            if prim[0] == "cyl":
                _, x, z, radii, y0, y1, yaw, colour, tex = prim
                r = max(radii)
                window = cam.window((x - r, y0, z - r), (x + r, y1, z + r))
                if window is None:
                    continue
                t, normal = hit_cylinder(cam, window, x, z, radii, y0, y1, yaw)
            else:
                shape, centre, size, yaw, colour, tex = prim
                extent = float(np.hypot(size[0], size[2]))
                lo = (centre[0] - extent, centre[1] - size[1], centre[2] - extent)
                hi = (centre[0] + extent, centre[1] + size[1], centre[2] + extent)
                window = cam.window(lo, hi)
                if window is None:
                    continue
                hit = hit_box if shape == "box" else hit_ellipsoid
                t, normal = hit(cam, window, centre, size, yaw)
            depth = frame.depth[window]
            closer = t < depth
            if not closer.any():
                continue
            depth[closer] = t[closer]
            frame.kind[window][closer] = OBSTACLE
            frame.obj[window][closer] = index
            frame.normal[window][closer] = normal[closer]
            albedo = np.broadcast_to(np.asarray(colour, dtype=np.float32), (int(closer.sum()), 3))
            if tex > 0:
                tc = t[closer]
                px = o[0] + tc * cam.dx[window][closer]
                py = o[1] + tc * cam.dy[window][closer]
                pz = o[2] + tc * cam.dz[window][closer]
                albedo = (
                    albedo * (1.0 + tex * sample_noise(2, (px + pz) * 60.0, py * 60.0))[:, None]
                )
            frame.albedo[window][closer] = np.clip(albedo, 0.0, 1.0)
            frame.emissive[window][closer] = 0.0

    return _shade(scene, cam, frame), (frame.kind == FLOOR).astype(np.int64)


def _shade(scene: Scene, cam: Camera, frame: Frame) -> np.ndarray:
    look = scene.look
    height, width = frame.depth.shape
    depth = np.where(np.isfinite(frame.depth), frame.depth, 60.0)
    o = cam.origin.astype(np.float32)
    px, py, pz = o[0] + depth * cam.dx, o[1] + depth * cam.dy, o[2] + depth * cam.dz
    n = frame.normal
    light = np.full((height, width), look["ambient"], dtype=np.float32)
    falloff2 = look["falloff"] ** 2
    lights = [(float(p[0]), float(p[1]), float(p[2]), float(w)) for p, w in scene.lights]
    for lx0, ly0, lz0, power in lights:
        lx, ly, lz = lx0 - px, ly0 - py, lz0 - pz
        d2 = lx * lx + ly * ly + lz * lz
        cos = (n[..., 0] * lx + n[..., 1] * ly + n[..., 2] * lz) / np.sqrt(d2 + 1e-6)
        light += power * (0.2 + 0.8 * np.maximum(cos, 0.0)) / (1.0 + d2 / falloff2)
    floor = frame.kind == FLOOR
    if floor.any():
        fx, fz = px[floor], pz[floor]
        factor = np.ones(fx.shape, dtype=np.float32)
        # Darker corners where floor meets walls.
        wall_d = np.minimum(fx - scene.left, scene.right - fx)
        factor *= 1.0 - 0.3 * np.exp(-np.maximum(wall_d, 0.0) / 0.25)
        for ob in scene.obstacles:
            d = np.hypot(fx - ob.x, fz - ob.z) - 0.7 * ob.radius
            factor *= 1.0 - 0.55 * np.exp(-np.square(np.maximum(d, 0.0)) / (0.05 + 0.2 * ob.radius))
        gloss = scene.floor.glossy
        spec = np.zeros_like(factor)
        if gloss > 0:
            for lx0, _, lz0, power in lights:
                spec += gloss * power * np.exp(-((fx - lx0) ** 2 + (fz - lz0) ** 2) / 0.6)
        light[floor] = light[floor] * factor + spec
    walls = frame.kind == WALL
    if walls.any():
        light[walls] *= 1.0 - 0.25 * np.exp(-np.maximum(py[walls], 0.0) / 0.2)

    radiance = frame.albedo * light[..., None] + frame.emissive[..., None]
    fog = np.exp(-depth / look["fog"])[..., None]
    radiance = radiance * fog + look["fog_colour"] * look["ambient"] * (1.0 - fog)
    # Exposure from the median brightness, then a soft filmic curve.
    median = float(np.median(radiance[::3, ::3].mean(axis=-1))) + 1e-4
    img = 1.0 - np.exp(-1.6 * radiance * (look["exposure"] / median))
    img = img * (look["cast"] / look["cast"].mean()).astype(np.float32)
    v = (np.arange(height, dtype=np.float32) + 0.5) / height - 0.5
    u = (np.arange(width, dtype=np.float32) + 0.5) / width - 0.5
    gu, gv = look["gradient"]
    shade = (1.0 + gu * u[None, :] + gv * v[:, None]) * (
        1.0 - look["vignette"] * (u[None, :] ** 2 + v[:, None] ** 2) * 2.0
    )
    img = img * shade[..., None]
    blur = look["blur"]
    if blur == "soft":
        img = _blur(img, np.array([0.2, 0.6, 0.2], dtype=np.float32), (0, 1))
    elif blur == "gauss":
        img = _blur(img, np.array([0.06, 0.24, 0.4, 0.24, 0.06], dtype=np.float32), (0, 1))
    elif blur == "motion":
        img = _blur(img, np.full(5, 0.2, dtype=np.float32), (1,))
    noise_rng = np.random.default_rng(look["noise_seed"])
    img = img + look["noise"] * noise_rng.standard_normal(img.shape, dtype=np.float32)
    img = np.round(np.clip(img, 0.0, 1.0) * 255.0) / 255.0
    return img.astype(np.float32)


def render_indoor_scene(
    rng: np.random.Generator, height: int, width: int, *, challenging: bool
) -> tuple[np.ndarray, np.ndarray, SceneInfo]:
    """Sample and render one indoor scene.

    Args:
        rng: the source of all randomness.
        height: image rows.
        width: image columns.
        challenging: sample obstacles and people in the robot's path (otherwise keep the
            path ahead clear).

    Returns:
        ``(image float32 [H, W, 3] in [0, 1], mask int64 [H, W] with 1 = free floor,
        info)``.
    """
    scene = _sample_scene(rng, challenging)
    image, mask = _render(scene, height, width)
    info = SceneInfo(
        layout=scene.layout,
        challenging=challenging,
        obstacles=[ob.kind for ob in scene.obstacles],
        in_path=sum(ob.in_path for ob in scene.obstacles),
        floor=scene.floor.kind,
        wall=scene.wall.kind,
    )
    return image, mask, info
