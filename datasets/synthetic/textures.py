"""Procedural textures with trackable corners at every scale.

Each material is a "dead leaves" image: opaque rectangles and discs dropped on top of
one another, sizes drawn from a power law (``p(r) ~ r^-3``, the scale-invariant
case). Its statistics resemble natural images and it is full of T- and L-junctions,
so a corner detector finds features both at 0.5 m (fine leaves) and at 20 m (large
leaves). Textures tile seamlessly (shapes wrap around the borders), and each comes
with a mip pyramid so that distant surfaces are filtered rather than aliased.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Material:
    """Look of a surface: grey range of the leaves and a fine grain."""

    name: str
    mean: float  # mean grey level (0..1)
    contrast: float  # spread of leaf grey levels (0..1)
    grain: float  # amplitude of the per-texel noise (0..1)
    min_size: float = 3.0  # smallest leaf (texels)
    max_size: float = 220.0  # largest leaf (texels)
    rect_fraction: float = 0.7  # rectangles (corners) vs discs
    lines: int = 0  # painted stripes (floor markings, panel seams)


MATERIALS: tuple[Material, ...] = (
    Material("concrete floor", 0.45, 0.35, 0.05, lines=6),
    Material("painted wall", 0.62, 0.35, 0.03, max_size=300.0, lines=4),
    Material("machine", 0.40, 0.55, 0.03, rect_fraction=0.85),
    Material("crate", 0.55, 0.45, 0.04, rect_fraction=0.95, max_size=160.0),
    Material("ceiling", 0.70, 0.25, 0.02, max_size=320.0, lines=8),
    Material("clutter", 0.50, 0.60, 0.04, min_size=2.0, max_size=120.0, rect_fraction=0.6),
)


def _power_law_sizes(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """Sizes with density ~ r^-3 on [lo, hi] (inverse-CDF sampling)."""
    u = rng.random(n)
    return 1.0 / np.sqrt(u / hi**2 + (1.0 - u) / lo**2)


def dead_leaves(material: Material, size: int, rng: np.random.Generator) -> np.ndarray:
    """A seamless ``size x size`` float32 texture in [0, 1]."""
    img = np.full((size, size), material.mean, np.float32)
    # enough leaves to cover the canvas several times over
    n = int(8 * size * size / (material.min_size * material.max_size))
    sizes = _power_law_sizes(rng, n, material.min_size, material.max_size)
    order = rng.permutation(n)  # random depth order: the visible leaves are scale-invariant
    centres = rng.random((n, 2)) * size
    greys = np.clip(material.mean + material.contrast * (rng.random(n) - 0.5) * 2.0, 0.02, 0.98)
    aspect = np.exp(rng.normal(0.0, 0.5, n))
    is_rect = rng.random(n) < material.rect_fraction
    for k in order:
        r = sizes[k]
        cx, cy = centres[k]
        g = float(greys[k])
        w, h = r * aspect[k], r / aspect[k]
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                x, y = cx + dx, cy + dy
                if x + w < 0 or x - w > size or y + h < 0 or y - h > size:
                    continue
                if is_rect[k]:
                    cv2.rectangle(img, (int(x - w), int(y - h)), (int(x + w), int(y + h)), g, -1)
                else:
                    cv2.ellipse(img, (int(x), int(y)), (max(1, int(w)), max(1, int(h))), 0, 0, 360, g, -1)
    for _ in range(material.lines):
        vertical = rng.random() < 0.5
        pos = int(rng.integers(0, size))
        width = int(rng.integers(2, 8))
        g = float(np.clip(material.mean + (0.4 if rng.random() < 0.5 else -0.35), 0, 1))
        if vertical:
            img[:, pos : pos + width] = g
        else:
            img[pos : pos + width, :] = g
    grain = rng.normal(0.0, material.grain, (size, size)).astype(np.float32)
    img += _blur_wrap(grain, 0.7)
    return np.clip(img, 0.0, 1.0)


def _blur_wrap(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a tiling image (OpenCV's blur has no wrap-around border)."""
    pad = int(np.ceil(3 * sigma))
    padded = np.pad(img, pad, mode="wrap")
    return cv2.GaussianBlur(padded, (0, 0), sigma)[pad:-pad, pad:-pad]


def mip_pyramid(texture: np.ndarray, min_size: int = 16) -> list[np.ndarray]:
    """Level 0 is the texture; each next level halves it (Gaussian pre-filter, wrap)."""
    levels = [texture]
    while levels[-1].shape[0] > min_size:
        prev = levels[-1]
        blurred = _blur_wrap(prev, 1.0)
        levels.append(np.ascontiguousarray(blurred[::2, ::2]))
    return levels


def make_textures(seed: int, size: int = 1024) -> list[list[np.ndarray]]:
    """The mip pyramids of every material in :data:`MATERIALS`, deterministic in ``seed``."""
    pyramids = []
    for i, m in enumerate(MATERIALS):
        rng = np.random.default_rng([seed, 7919, i])
        pyramids.append(mip_pyramid(dead_leaves(m, size, rng)))
    return pyramids
