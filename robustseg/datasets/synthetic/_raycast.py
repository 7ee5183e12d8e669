"""Private plumbing of the synthetic scenes: a vectorised pinhole ray caster in numpy.

World frame: ``x`` to the right, ``y`` up (the floor is ``y = 0``), ``z`` forward along the
corridor. A :class:`Camera` holds one ray per pixel; primitives (axis-aligned rectangles,
yawed boxes and ellipsoids, vertical cylinders) are intersected with all rays at once (or
with the rays of the primitive's projected bounding window) and written into a
:class:`Frame` with a depth test, so occlusion and perspective are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Camera", "Frame", "Window", "hit_box", "hit_cylinder", "hit_ellipsoid", "hit_quad"]

Window = tuple[slice, slice]

_EPS = 1e-4


class Camera:
    """Pinhole camera with one ray per pixel centre.

    Args:
        height: image rows.
        width: image columns.
        position: camera centre ``(x, y, z)``.
        hfov: horizontal field of view in radians.
        pitch: downward tilt in radians.
        yaw: turn towards ``+x`` in radians.
        principal: principal point offset ``(du, dv)`` in pixels from the image centre.
    """

    def __init__(
        self,
        height: int,
        width: int,
        *,
        position: tuple[float, float, float],
        hfov: float,
        pitch: float = 0.0,
        yaw: float = 0.0,
        principal: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        self.height, self.width = height, width
        self.origin = np.asarray(position, dtype=np.float64)
        self.f = (width / 2.0) / math.tan(hfov / 2.0)
        self.cu = width / 2.0 + principal[0]
        self.cv = height / 2.0 + principal[1]
        sp, cp, sy, cy = math.sin(pitch), math.cos(pitch), math.sin(yaw), math.cos(yaw)
        self.right = np.array([cy, 0.0, -sy])
        self.up = np.array([sy * sp, cp, cy * sp])
        self.forward = np.array([sy * cp, -sp, cy * cp])
        xc = ((np.arange(width, dtype=np.float32) + 0.5) - self.cu) / self.f
        yc = -((np.arange(height, dtype=np.float32) + 0.5) - self.cv) / self.f
        xg, yg = np.meshgrid(xc, yc)
        r, u, fw = self.right, self.up, self.forward
        self.dx = (xg * r[0] + yg * u[0] + fw[0]).astype(np.float32)
        self.dy = (xg * r[1] + yg * u[1] + fw[1]).astype(np.float32)
        self.dz = (xg * r[2] + yg * u[2] + fw[2]).astype(np.float32)

    def window(
        self, lo: tuple[float, float, float], hi: tuple[float, float, float]
    ) -> Window | None:
        """The pixel window covering the axis-aligned box ``lo``..``hi`` (``None``: off-screen)."""
        xs = np.array([lo[0], hi[0]])
        ys = np.array([lo[1], hi[1]])
        zs = np.array([lo[2], hi[2]])
        corners = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
        q = corners - self.origin
        depth = q @ self.forward
        if np.any(depth < 0.05):
            if np.all(depth < 0.05):
                return None
            return slice(0, self.height), slice(0, self.width)
        u = self.cu + self.f * (q @ self.right) / depth
        v = self.cv - self.f * (q @ self.up) / depth
        u0, u1 = max(0, math.floor(u.min()) - 1), min(self.width, math.ceil(u.max()) + 1)
        v0, v1 = max(0, math.floor(v.min()) - 1), min(self.height, math.ceil(v.max()) + 1)
        if u0 >= u1 or v0 >= v1:
            return None
        return slice(v0, v1), slice(u0, u1)

    def rays(self, window: Window | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray directions ``(dx, dy, dz)`` of the window (all pixels when ``None``)."""
        if window is None:
            return self.dx, self.dy, self.dz
        return self.dx[window], self.dy[window], self.dz[window]


@dataclass
class Frame:
    """Per-pixel buffers filled by the depth test.

    Attributes:
        depth: ray parameter of the nearest hit (``inf`` where none).
        kind: surface kind of the nearest hit (``-1`` where none).
        normal: unit normal ``[H, W, 3]``.
        albedo: base colour ``[H, W, 3]``.
        emissive: emitted light ``[H, W]`` (lamps, windows).
        obj: index of the obstacle hit (``-1`` for scene surfaces).
    """

    depth: np.ndarray
    kind: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    emissive: np.ndarray
    obj: np.ndarray

    @classmethod
    def empty(cls, height: int, width: int) -> Frame:
        """Buffers of an image with nothing hit yet."""
        return cls(
            depth=np.full((height, width), np.inf, dtype=np.float32),
            kind=np.full((height, width), -1, dtype=np.int8),
            normal=np.zeros((height, width, 3), dtype=np.float32),
            albedo=np.zeros((height, width, 3), dtype=np.float32),
            emissive=np.zeros((height, width), dtype=np.float32),
            obj=np.full((height, width), -1, dtype=np.int16),
        )


def hit_quad(
    cam: Camera,
    axis: int,
    offset: float,
    bounds: tuple[tuple[float, float], tuple[float, float]],
) -> np.ndarray:
    """Ray parameter of the hits on an axis-aligned rectangle (``inf`` where missed).

    Args:
        cam: the camera.
        axis: the normal axis (0 = x, 1 = y, 2 = z).
        offset: the plane's coordinate on that axis.
        bounds: ``(lo, hi)`` on the two other axes, in increasing axis order.
    """
    d = cam.rays()
    o = [float(v) for v in cam.origin]  # Python floats keep the arithmetic in float32
    others = [a for a in range(3) if a != axis]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - o[axis]) / d[axis]
    valid = t > _EPS
    for a, (lo, hi) in zip(others, bounds, strict=True):
        p = o[a] + t * d[a]
        valid &= (p >= lo) & (p <= hi)
    return np.where(valid, t, np.inf).astype(np.float32)


def _to_local(
    cam: Camera, window: Window, centre: np.ndarray, yaw: float
) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray, np.ndarray]:
    """The camera origin (Python floats) and window rays in the frame of a yawed object."""
    dx, dy, dz = cam.rays(window)
    qx, qy, qz = (float(v) for v in cam.origin - centre)
    c, s = math.cos(yaw), math.sin(yaw)
    lx, lz = c * dx - s * dz, s * dx + c * dz
    return (c * qx - s * qz, qy, s * qx + c * qz), lx, dy, lz


def _to_world(nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * nx + s * nz, ny, -s * nx + c * nz], axis=-1).astype(np.float32)


def hit_box(
    cam: Camera, window: Window, centre: np.ndarray, half: np.ndarray, yaw: float
) -> tuple[np.ndarray, np.ndarray]:
    """Hits on a box turned by ``yaw`` about the vertical axis through its centre.

    Returns:
        ``(t, normal)`` over the window: ray parameter (``inf`` where missed), world normals.
    """
    o, lx, ly, lz = _to_local(cam, window, centre, yaw)
    h = [float(v) for v in half]
    near = []
    for a, d in enumerate((lx, ly, lz)):
        d = np.where(np.abs(d) < 1e-9, np.float32(1e-9), d)
        t1 = (-h[a] - o[a]) / d
        t2 = (h[a] - o[a]) / d
        near.append((np.minimum(t1, t2), np.maximum(t1, t2)))
    t_near = np.maximum(np.maximum(near[0][0], near[1][0]), near[2][0])
    t_far = np.minimum(np.minimum(near[0][1], near[1][1]), near[2][1])
    hit = (t_near <= t_far) & (t_near > _EPS)
    zeros = np.zeros_like(lx)
    normals = []
    for a, d in enumerate((lx, ly, lz)):
        normals.append(np.where(near[a][0] == t_near, -np.sign(d), zeros))
    normal = _to_world(normals[0], normals[1], normals[2], yaw)
    return np.where(hit, t_near, np.inf).astype(np.float32), normal


def hit_ellipsoid(
    cam: Camera, window: Window, centre: np.ndarray, radii: np.ndarray, yaw: float
) -> tuple[np.ndarray, np.ndarray]:
    """Hits on an ellipsoid with semi-axes ``radii``, turned by ``yaw``.

    Returns:
        ``(t, normal)`` over the window.
    """
    o, lx, ly, lz = _to_local(cam, window, centre, yaw)
    r = [float(v) for v in radii]
    on = [o[k] / r[k] for k in range(3)]
    dxn, dyn, dzn = lx / r[0], ly / r[1], lz / r[2]
    a = dxn * dxn + dyn * dyn + dzn * dzn
    b = 2.0 * (on[0] * dxn + on[1] * dyn + on[2] * dzn)
    c = on[0] ** 2 + on[1] ** 2 + on[2] ** 2 - 1.0
    disc = b * b - 4.0 * a * c
    hit = disc >= 0.0
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    hit &= t > _EPS
    px, py, pz = o[0] + t * lx, o[1] + t * ly, o[2] + t * lz
    nx, ny, nz = px / r[0] ** 2, py / r[1] ** 2, pz / r[2] ** 2
    norm = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-9
    normal = _to_world(nx / norm, ny / norm, nz / norm, yaw)
    return np.where(hit, t, np.inf).astype(np.float32), normal


def hit_cylinder(
    cam: Camera,
    window: Window,
    x: float,
    z: float,
    radii: tuple[float, float],
    y0: float,
    y1: float,
    yaw: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Hits on a closed vertical cylinder of elliptic section (semi-axes ``radii`` in the
    local x / z directions, turned by ``yaw``; axis at ``(x, z)``, from ``y0`` to ``y1``).

    Returns:
        ``(t, normal)`` over the window.
    """
    o, lx, dy, lz = _to_local(cam, window, np.array([x, 0.0, z]), yaw)
    rx, rz = float(radii[0]), float(radii[1])
    qx, qy, qz = o[0] / rx, o[1], o[2] / rz
    dx, dz = lx / rx, lz / rz
    a = dx * dx + dz * dz + 1e-12
    b = 2.0 * (qx * dx + qz * dz)
    c = qx * qx + qz * qz - 1.0
    disc = b * b - 4.0 * a * c
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    py = qy + t_side * dy
    side = (disc >= 0.0) & (t_side > _EPS) & (py >= y0) & (py <= y1)
    t = np.where(side, t_side, np.inf)
    nx = np.where(side, (qx + t_side * dx) / rx, 0.0)
    nz = np.where(side, (qz + t_side * dz) / rz, 0.0)
    norm = np.sqrt(nx * nx + nz * nz) + 1e-9
    nx, nz = nx / norm, nz / norm
    ny = np.zeros_like(nx)
    cap_y = y1 if qy > y1 else (y0 if qy < y0 else None)
    if cap_y is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = (cap_y - qy) / dy
        cx, cz = qx + t_cap * dx, qz + t_cap * dz
        cap = (t_cap > _EPS) & (cx * cx + cz * cz <= 1.0) & (t_cap < t)
        t = np.where(cap, t_cap, t)
        nx, nz = np.where(cap, 0.0, nx), np.where(cap, 0.0, nz)
        ny = np.where(cap, 1.0 if cap_y == y1 else -1.0, ny)
    return t.astype(np.float32), _to_world(nx, ny, nz, yaw)
