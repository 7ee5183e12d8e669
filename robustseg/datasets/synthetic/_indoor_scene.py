"""Private plumbing of ``synthetic-indoor``: rendering one sampled indoor scene.

The scene (a corridor or a room with doors, doorways, lamps, windows, rugs and obstacles) is
sampled by :mod:`robustseg.datasets.synthetic._indoor_layout`. Everything is ray cast in 3-D
with :mod:`robustseg.datasets.synthetic._raycast`, so perspective, scale and occlusion are
exact; the free-space mask is "the nearest surface is the floor". Appearance: procedural floor
textures (tiles, wood planks, carpet, linoleum, checkerboard), wall paint / wainscot / panels /
bricks, point-light shading with falloff, specular floor highlights, contact shadows,
corner occlusion, fog, exposure, colour cast, vignetting, sensor noise and occasional blur.

Materials live in :mod:`robustseg.datasets.synthetic._indoor_materials`, obstacles in
:mod:`robustseg.datasets.synthetic._indoor_objects`. Everything random comes from the
``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robustseg.datasets.synthetic._indoor_layout import (
    CEILING,
    FLOOR,
    OBSTACLE,
    WALL,
    Quad,
    Scene,
    sample_scene,
)
from robustseg.datasets.synthetic._indoor_materials import sample_noise
from robustseg.datasets.synthetic._raycast import (
    Camera,
    Frame,
    Window,
    hit_box,
    hit_cylinder,
    hit_ellipsoid,
    hit_quad,
)

__all__ = ["CEILING", "FLOOR", "OBSTACLE", "WALL", "SceneInfo", "render_indoor_scene"]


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
    """Ray cast ``scene``: the shaded image ``[H, W, 3]`` and the free-floor mask ``[H, W]``."""
    cam = Camera(height, width, **scene.camera)
    frame = Frame.empty(height, width)
    _draw_quads(scene, cam, frame)
    for index, ob in enumerate(scene.obstacles):
        for prim in ob.prims:
            _draw_primitive(cam, frame, prim, index)
    return _shade(scene, cam, frame), (frame.kind == FLOOR).astype(np.int64)


def _draw_quads(scene: Scene, cam: Camera, frame: Frame) -> None:
    """The room: the nearest quad per pixel (the first one on ties), then its surface."""
    surface = np.full(frame.depth.shape, -1, dtype=np.int16)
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


def _hit_primitive(
    cam: Camera, prim: tuple[Any, ...]
) -> tuple[Window, np.ndarray, np.ndarray] | None:
    """``(window, t, normal)`` of an obstacle primitive's rays, None when it is off screen."""
    if prim[0] == "cyl":
        _, x, z, radii, y0, y1, yaw, _, _ = prim
        r = max(radii)
        window = cam.window((x - r, y0, z - r), (x + r, y1, z + r))
        if window is None:
            return None
        return (window, *hit_cylinder(cam, window, x, z, radii, y0, y1, yaw))
    shape, centre, size, yaw, _, _ = prim
    extent = float(np.hypot(size[0], size[2]))
    lo = (centre[0] - extent, centre[1] - size[1], centre[2] - extent)
    hi = (centre[0] + extent, centre[1] + size[1], centre[2] + extent)
    window = cam.window(lo, hi)
    if window is None:
        return None
    hit = hit_box if shape == "box" else hit_ellipsoid
    return (window, *hit(cam, window, centre, size, yaw))


def _draw_primitive(cam: Camera, frame: Frame, prim: tuple[Any, ...], index: int) -> None:
    """Obstacle ``index``'s primitive where it is nearer than what is drawn (``tex``: grain)."""
    hit = _hit_primitive(cam, prim)
    if hit is None:
        return
    window, t, normal = hit
    colour, tex = prim[-2:]
    depth = frame.depth[window]
    closer = t < depth
    if not closer.any():
        return
    depth[closer] = t[closer]
    frame.kind[window][closer] = OBSTACLE
    frame.obj[window][closer] = index
    frame.normal[window][closer] = normal[closer]
    albedo = np.broadcast_to(np.asarray(colour, dtype=np.float32), (int(closer.sum()), 3))
    if tex > 0:
        o = cam.origin.astype(np.float32)
        tc = t[closer]
        px = o[0] + tc * cam.dx[window][closer]
        py = o[1] + tc * cam.dy[window][closer]
        pz = o[2] + tc * cam.dz[window][closer]
        albedo = albedo * (1.0 + tex * sample_noise(2, (px + pz) * 60.0, py * 60.0))[:, None]
    frame.albedo[window][closer] = np.clip(albedo, 0.0, 1.0)
    frame.emissive[window][closer] = 0.0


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
    scene = sample_scene(rng, challenging)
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
