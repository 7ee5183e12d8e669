"""Private plumbing of ``synthetic-indoor``: procedural noise, colours and surface materials.

Floors (tiles, checkerboard, wood planks, carpet, linoleum) and walls (paint, wainscot,
panels, bricks, tiles, baseboards) are functions of metric surface coordinates, so their
texture shrinks correctly with distance in the ray-cast image.
"""

from __future__ import annotations

import colorsys
import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FloorMaterial",
    "WallMaterial",
    "floor_material",
    "hsv",
    "jitter",
    "sample_noise",
    "wall_material",
]


# ----------------------------------------------------------------------------- noise
@functools.cache
def _noise(level: int) -> np.ndarray:
    """A tileable 256x256 noise texture (zero mean, unit std); level 0 is white noise."""
    rng = np.random.default_rng(7919 + level)
    white = rng.standard_normal((256, 256))
    sigma = (0.0, 1.0, 3.0, 8.0, 24.0)[level]
    if sigma > 0:
        freq = np.fft.fftfreq(256)
        gauss = np.exp(-2.0 * (math.pi * sigma) ** 2 * (freq[:, None] ** 2 + freq[None, :] ** 2))
        white = np.real(np.fft.ifft2(np.fft.fft2(white) * gauss))
    white = (white - white.mean()) / (white.std() + 1e-12)
    return white.astype(np.float32)


def sample_noise(level: int, a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Noise texture ``level`` (0 white .. 4 smoothest) at texel coordinates ``(a, b)``,
    wrapping around (the textures tile)."""
    tex = _noise(level)
    return tex[np.floor(a).astype(np.int64) & 255, np.floor(b).astype(np.int64) & 255]


def hsv(h: float, s: float, v: float) -> np.ndarray:
    """An RGB colour ``(3,)`` in [0, 1] from hue (wrapped), saturation and value (clipped)."""
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0)))


def jitter(rng: np.random.Generator, colour: np.ndarray, amount: float) -> np.ndarray:
    """``colour`` with each channel scaled by a factor uniform in ``1 +- amount``."""
    return np.clip(colour * rng.uniform(1.0 - amount, 1.0 + amount, size=3), 0.0, 1.0)


# ----------------------------------------------------------------------------- materials
@dataclass
class FloorMaterial:
    """Procedural floor: ``kind`` in tiles, checker, wood, carpet, linoleum."""

    kind: str
    base: np.ndarray
    second: np.ndarray
    scale: float
    grout: np.ndarray
    variation: float
    offset: tuple[float, float]
    glossy: float

    def albedo(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Colours ``[N, 3]`` at floor points ``(x, z)``."""
        ox, oz = self.offset
        xs, zs = x + ox, z + oz
        base = np.broadcast_to(self.base, (x.size, 3)).astype(np.float32)
        col: np.ndarray
        if self.kind in ("tiles", "checker"):
            i, j = np.floor(xs / self.scale), np.floor(zs / self.scale)
            tint = 1.0 + self.variation * sample_noise(0, i * 37.0, j * 91.0)
            col = base * tint[:, None]
            if self.kind == "checker":
                odd = ((i + j) % 2).astype(bool)
                col = np.where(odd[:, None], self.second * tint[:, None], col)
            fx, fz = xs / self.scale - i, zs / self.scale - j
            g = 0.035
            line = (fx < g) | (fz < g)
            col = np.where(line[:, None], self.grout, col)
            col = col * (1.0 + 0.04 * sample_noise(2, xs * 60.0, zs * 60.0))[:, None]
        elif self.kind == "wood":
            i = np.floor(xs / self.scale)
            length = 1.2
            zz = zs + sample_noise(0, i * 53.0, 11.0) * 3.0
            k = np.floor(zz / length)
            tint = 1.0 + self.variation * sample_noise(0, i * 19.0, k * 29.0)
            grain = 0.07 * sample_noise(1, xs * 120.0, zz * 6.0) + 0.05 * sample_noise(
                3, xs * 30.0, zz * 20.0
            )
            col = base * (tint + grain)[:, None]
            seam = (xs / self.scale - i < 0.05) | (zz / length - k < 0.01)
            col = np.where(seam[:, None], col * 0.55, col)
        elif self.kind == "carpet":
            fine = 0.12 * sample_noise(1, xs * 150.0, zs * 150.0)
            coarse = 0.08 * sample_noise(3, xs * 12.0, zs * 12.0)
            col = base * (1.0 + fine + coarse)[:, None]
            if self.variation > 0.12:  # patterned carpet: soft stripes of the second colour
                stripe = 0.5 + 0.5 * np.sin(zs * (2 * math.pi / self.scale))
                col = col * (1 - 0.5 * stripe[:, None]) + self.second * 0.5 * stripe[:, None]
        else:  # linoleum / concrete
            mottle = 0.1 * sample_noise(4, xs * 25.0, zs * 25.0) + 0.05 * sample_noise(
                2, xs * 80.0, zs * 80.0
            )
            speck = (sample_noise(0, xs * 300.0, zs * 300.0) > 2.3) * 0.25
            col = base * (1.0 + mottle - speck)[:, None]
        return np.clip(col, 0.0, 1.0).astype(np.float32)


@dataclass
class WallMaterial:
    """Procedural wall: ``kind`` in paint, wainscot, panels, bricks, tiles."""

    kind: str
    base: np.ndarray
    second: np.ndarray
    split: float
    baseboard: np.ndarray | None
    baseboard_h: float

    def albedo(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Colours ``[N, 3]`` at wall points (``u`` along the wall, ``y`` up)."""
        col: np.ndarray = np.broadcast_to(self.base, (u.size, 3)).astype(np.float32)
        noise = 0.03 * sample_noise(2, u * 50.0, y * 50.0) + 0.02 * sample_noise(
            4, u * 10.0, y * 10.0
        )
        if self.kind == "wainscot":
            col = np.where((y < self.split)[:, None], self.second, col)
            col = np.where((np.abs(y - self.split) < 0.02)[:, None], self.second * 0.7, col)
        elif self.kind == "panels":
            f = (u / 0.6) % 1.0
            col = np.where((f < 0.03)[:, None], col * 0.75, col)
        elif self.kind == "bricks":
            row = np.floor(y / 0.075)
            shift = (row % 2) * 0.11
            fu, fy = ((u + shift) / 0.22) % 1.0, (y / 0.075) % 1.0
            tint = 1.0 + 0.12 * sample_noise(0, row * 7.0, np.floor((u + shift) / 0.22) * 13.0)
            col = col * tint[:, None]
            mortar = (fu < 0.06) | (fy < 0.12)
            col = np.where(mortar[:, None], self.second, col)
        elif self.kind == "tiles":
            fu, fy = (u / 0.15) % 1.0, (y / 0.15) % 1.0
            tiled = y < self.split
            line = tiled & ((fu < 0.06) | (fy < 0.06))
            col = np.where(tiled[:, None], self.second, col)
            col = np.where(line[:, None], self.second * 0.8, col)
        col = col * (1.0 + noise)[:, None]
        if self.baseboard is not None:
            col = np.where((y < self.baseboard_h)[:, None], self.baseboard, col)
        return np.clip(col, 0.0, 1.0).astype(np.float32)


def floor_material(rng: np.random.Generator) -> FloorMaterial:
    """A random floor material (kind, colours, scale, gloss)."""
    kind = str(
        rng.choice(
            ["tiles", "checker", "wood", "carpet", "linoleum"], p=[0.27, 0.08, 0.25, 0.2, 0.2]
        )
    )
    if kind == "wood":
        base = hsv(rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.8))
        scale = rng.uniform(0.1, 0.25)
    elif kind == "carpet":
        base = hsv(rng.uniform(0, 1), rng.uniform(0.1, 0.6), rng.uniform(0.2, 0.65))
        scale = rng.uniform(0.3, 1.0)
    elif kind in ("tiles", "checker"):
        base = hsv(rng.uniform(0.05, 0.6), rng.uniform(0.0, 0.3), rng.uniform(0.45, 0.9))
        scale = rng.uniform(0.3, 0.9)
    else:
        base = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.35), rng.uniform(0.35, 0.8))
        scale = 1.0
    second = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.5), rng.uniform(0.1, 0.9))
    grout = base * rng.uniform(0.5, 0.9) if rng.random() < 0.7 else base * rng.uniform(1.05, 1.3)
    return FloorMaterial(
        kind=kind,
        base=base,
        second=second,
        scale=float(scale),
        grout=np.clip(grout, 0, 1),
        variation=float(rng.uniform(0.02, 0.2)),
        offset=(float(rng.uniform(0, 10)), float(rng.uniform(0, 10))),
        glossy=float(
            rng.uniform(0.0, 0.6) if kind in ("tiles", "checker", "linoleum", "wood") else 0.0
        ),
    )


def wall_material(rng: np.random.Generator, floor: FloorMaterial) -> WallMaterial:
    """A random wall material; one in five takes the floor's colour (a hard case)."""
    kind = str(
        rng.choice(
            ["paint", "wainscot", "panels", "bricks", "tiles"], p=[0.45, 0.2, 0.12, 0.1, 0.13]
        )
    )
    if rng.random() < 0.2:  # hard case: walls coloured like the floor
        base = jitter(rng, floor.base, 0.1)
    elif kind == "bricks":
        base = hsv(rng.uniform(0.0, 0.08), rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.75))
    else:
        base = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.25), rng.uniform(0.55, 0.95))
    second = hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.5), rng.uniform(0.3, 0.9))
    if kind == "bricks":
        second = np.full(3, rng.uniform(0.5, 0.85))
    baseboard = None
    if rng.random() < 0.65:
        baseboard = hsv(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.1, 0.95))
    return WallMaterial(
        kind=kind,
        base=base,
        second=second,
        split=float(rng.uniform(0.8, 1.3)),
        baseboard=baseboard,
        baseboard_h=float(rng.uniform(0.06, 0.15)),
    )
