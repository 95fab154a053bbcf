"""Materials and procedural textures of the synthetic scenes, packed into one texture atlas.

Every material is a periodic tile made from seeded noise (:func:`build_atlas`), anchored to the
world by the planar texture mapping of :mod:`fusionmapping.data.synth_mesh`, so a surface shows the
same texture from every viewpoint (what a photometric loss needs). The renderer in
:mod:`fusionmapping.data.synth_render` samples the atlas; each material also carries the LiDAR
reflectivity the renderer gives its returns.

Everything here is deterministic given the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

# --------------------------------------------------------------------------------------------
# Materials and textures
# --------------------------------------------------------------------------------------------

TEXTURE_SIZE = 256
"""Texels per side of one (periodic) texture tile."""


@dataclass(frozen=True)
class Material:
    name: str
    tile_m: float
    """World size of one texture tile (metres per TEXTURE_SIZE texels)."""
    reflectivity: float
    """LiDAR reflectance at normal incidence, in [0, 1]."""
    make: Callable[[np.random.Generator, int], np.ndarray]
    """(rng, n) -> (n, n, 3) float32 RGB in [0, 1], periodic in both axes."""


def _fft_noise(rng: np.random.Generator, n: int, beta: float, aniso: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Periodic (tileable) 1/f^beta noise, zero mean, unit std; ``aniso`` stretches (u, v)."""
    white = rng.standard_normal((n, n))
    ky = np.fft.fftfreq(n)[:, None] * n * aniso[1]
    kx = np.fft.rfftfreq(n)[None, :] * n * aniso[0]
    k = np.sqrt(kx * kx + ky * ky)
    k[0, 0] = 1.0
    spec = np.fft.rfft2(white) / k**beta
    spec[0, 0] = 0.0
    out = np.fft.irfft2(spec, s=(n, n))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _rgb(c, shape) -> np.ndarray:
    return np.broadcast_to(np.asarray(c, np.float32), shape + (3,)).copy()


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) texel-centre coordinates in [0, 1); row index is v."""
    v, u = np.mgrid[0:n, 0:n].astype(np.float32)
    return (u + 0.5) / n, (v + 0.5) / n


def _tex_asphalt(rng, n):
    img = _rgb((0.31, 0.31, 0.32), (n, n))
    g = 0.07 * _fft_noise(rng, n, 0.5) + 0.05 * _fft_noise(rng, n, 1.6)
    speck = (rng.random((n, n)) > 0.985).astype(np.float32) * 0.18
    return img + (g + speck)[..., None]


def _tex_marking(rng, n):
    img = _rgb((0.86, 0.86, 0.82), (n, n))
    wear = np.clip(_fft_noise(rng, n, 1.4) - 0.8, 0, None) * 0.35
    return img * (1 - wear[..., None]) + 0.04 * _fft_noise(rng, n, 0.6)[..., None]


def _tex_kerb(rng, n):
    u, _ = _grid(n)
    img = _rgb((0.62, 0.61, 0.58), (n, n)) + 0.06 * _fft_noise(rng, n, 1.0)[..., None]
    joints = (np.abs(((u * 2.0) % 1.0) - 0.5) > 0.49).astype(np.float32)  # a joint every metre
    return img * (1 - 0.45 * joints[..., None])


def _tex_paving(rng, n):
    u, v = _grid(n)
    cells = 8  # 0.3 m slabs on a 2.4 m tile
    iu, iv = (u * cells).astype(int), (v * cells).astype(int)
    tint = 0.5 + 0.12 * rng.standard_normal((cells, cells))
    img = np.repeat(tint[iv, iu][..., None], 3, axis=2) * np.array([1.0, 0.97, 0.92], np.float32)
    fu, fv = (u * cells) % 1.0, (v * cells) % 1.0
    joint = ((fu < 0.05) | (fv < 0.05)).astype(np.float32)
    img = img * (1 - 0.5 * joint[..., None]) + 0.05 * _fft_noise(rng, n, 0.8)[..., None]
    return img.astype(np.float32)


def _tex_grass(rng, n):
    base = _rgb((0.24, 0.38, 0.14), (n, n))
    dry = np.clip(0.5 + 0.5 * _fft_noise(rng, n, 2.0), 0, 1)[..., None]
    img = base * (1 - dry * 0.5) + np.array([0.42, 0.36, 0.22], np.float32) * dry * 0.5
    return img + 0.08 * _fft_noise(rng, n, 0.4)[..., None]


def _tex_dirt(rng, n):
    img = _rgb((0.42, 0.37, 0.30), (n, n))
    return img + (0.07 * _fft_noise(rng, n, 1.2) + 0.04 * _fft_noise(rng, n, 0.4))[..., None]


def _facade(rng, n, wall: np.ndarray, *, window_u=(0.27, 0.73), window_v=(0.3, 0.8)) -> np.ndarray:
    """One 3 m x 3 m bay (one storey): wall texture with a framed window."""
    u, v = _grid(n)
    img = wall.copy()
    frame = 0.02
    inside = (u > window_u[0]) & (u < window_u[1]) & (v > window_v[0]) & (v < window_v[1])
    glass = (u > window_u[0] + frame) & (u < window_u[1] - frame) & (v > window_v[0] + frame) & (v < window_v[1] - frame)
    mullion = glass & (np.abs(u - 0.5 * (window_u[0] + window_u[1])) < 0.008)
    refl = 0.16 + 0.10 * (1 - v) + 0.05 * _fft_noise(rng, n, 1.8)
    img[inside] = (0.82, 0.82, 0.80)
    img[glass] = np.stack([refl * 0.8, refl * 0.9, refl * 1.1], -1)[glass]
    img[mullion] = (0.8, 0.8, 0.78)
    sill = (u > window_u[0] - 0.02) & (u < window_u[1] + 0.02) & (v > window_v[0] - 0.035) & (v < window_v[0])
    img[sill] = (0.7, 0.7, 0.68)
    return img


def _tex_plaster(rng, n):
    wall = _rgb((0.84, 0.80, 0.72), (n, n)) + (0.04 * _fft_noise(rng, n, 1.1) + 0.025 * _fft_noise(rng, n, 0.3))[..., None]
    return _facade(rng, n, wall)


def _tex_brick(rng, n):
    u, v = _grid(n)
    rows = 48  # 6.25 cm courses on a 3 m storey
    row = (v * rows).astype(int)
    cols = 12  # 25 cm bricks
    uu = u * cols + 0.5 * (row % 2)
    brick_id = (np.floor(uu).astype(int) % cols) + cols * row
    tint = 0.85 + 0.15 * rng.standard_normal(cols * rows)
    mortar = ((v * rows) % 1.0 < 0.16) | ((uu % 1.0) < 0.04)
    wall = np.stack([0.62 * tint[brick_id], 0.33 * tint[brick_id], 0.24 * tint[brick_id]], -1).astype(np.float32)
    wall[mortar] = (0.72, 0.70, 0.66)
    wall += 0.035 * _fft_noise(rng, n, 0.7)[..., None]
    return _facade(rng, n, wall, window_u=(0.25, 0.75), window_v=(0.28, 0.82))


def _tex_concrete_panel(rng, n):
    u, v = _grid(n)
    wall = _rgb((0.66, 0.66, 0.64), (n, n)) + (0.05 * _fft_noise(rng, n, 1.3) + 0.03 * _fft_noise(rng, n, 0.5))[..., None]
    seam = (np.abs(u - 0.02) < 0.006) | (np.abs(v - 0.98) < 0.006)
    wall[seam] *= 0.6
    return _facade(rng, n, wall, window_u=(0.12, 0.88), window_v=(0.25, 0.85))


def _tex_shopfront(rng, n):
    u, v = _grid(n)
    wall = _rgb((0.30, 0.30, 0.32), (n, n)) + 0.03 * _fft_noise(rng, n, 1.0)[..., None]
    return _facade(rng, n, wall, window_u=(0.06, 0.94), window_v=(0.06, 0.78))


def _tex_car_paint(rng, n):
    u, v = _grid(n)
    img = _rgb((0.82, 0.82, 0.82), (n, n)) + 0.03 * _fft_noise(rng, n, 1.6)[..., None]
    stripe = np.abs(((v * 6.0) % 1.0) - 0.5) < 0.015  # trim lines every 0.5 m of height
    img[stripe] *= 0.55
    door = np.abs(((u * 3.0) % 1.0) - 0.5) < 0.006  # door gaps every metre
    img[door] *= 0.5
    return img


def _tex_car_glass(rng, n):
    _, v = _grid(n)
    r = 0.12 + 0.08 * np.abs(_fft_noise(rng, n, 2.2, aniso=(0.3, 1.0)))
    return np.stack([r * 0.85, r * 0.95, r * 1.15], -1).astype(np.float32) + (0.06 * (1 - v))[..., None]


def _tex_rubber(rng, n):
    return _rgb((0.07, 0.07, 0.08), (n, n)) + 0.02 * _fft_noise(rng, n, 0.8)[..., None]


def _tex_metal(rng, n):
    return _rgb((0.55, 0.56, 0.58), (n, n)) + 0.07 * _fft_noise(rng, n, 1.2, aniso=(1.0, 0.1))[..., None]


def _tex_sign(rng, n):
    u, v = _grid(n)
    r = np.sqrt((u - 0.5) ** 2 + (v - 0.5) ** 2)
    img = _rgb((0.93, 0.93, 0.93), (n, n))
    img[(r > 0.32) & (r < 0.43)] = (0.82, 0.08, 0.08)
    img[r >= 0.43] = (0.55, 0.55, 0.57)
    bar = (np.abs(v - 0.5) < 0.05) & (np.abs(u - 0.5) < 0.22)
    img[bar] = (0.1, 0.1, 0.1)
    return img + 0.02 * _fft_noise(rng, n, 1.0)[..., None]


def _tex_bark(rng, n):
    img = _rgb((0.33, 0.24, 0.16), (n, n))
    return img + (0.10 * _fft_noise(rng, n, 1.3, aniso=(1.0, 0.12)) + 0.04 * _fft_noise(rng, n, 0.5))[..., None]


def _tex_foliage(rng, n):
    leaves = _fft_noise(rng, n, 0.9)
    light = np.clip(0.5 + 0.35 * leaves, 0.05, 1.0)
    img = np.stack([0.18 * light, 0.36 * light, 0.10 * light], -1)
    hue = _fft_noise(rng, n, 2.0)[..., None] * np.array([0.04, 0.03, 0.0], np.float32)
    return (img + hue).astype(np.float32)


def _tex_concrete(rng, n):
    u, v = _grid(n)
    img = _rgb((0.60, 0.59, 0.56), (n, n)) + (0.06 * _fft_noise(rng, n, 1.2) + 0.03 * _fft_noise(rng, n, 0.4))[..., None]
    blocks = ((v * 5.0) % 1.0 < 0.03) | (((u * 2.5 + 0.5 * np.floor(v * 5.0)) % 1.0) < 0.015)
    img[blocks] *= 0.7
    return img


def _tex_floor(rng, n):
    u, v = _grid(n)
    cells = 4  # 0.6 m tiles on a 2.4 m tile
    iu, iv = (u * cells).astype(int), (v * cells).astype(int)
    checker = ((iu + iv) % 2).astype(np.float32)
    tint = 0.03 * rng.standard_normal((cells, cells))[iv, iu]
    base = 0.55 + 0.08 * checker + tint
    img = np.stack([base * 0.95, base * 0.9, base * 0.82], -1).astype(np.float32)
    speck = 0.06 * _fft_noise(rng, n, 0.2) + 0.04 * _fft_noise(rng, n, 1.5)
    joint = (((u * cells) % 1.0) < 0.01) | (((v * cells) % 1.0) < 0.01)
    img = img + speck[..., None]
    img[joint] *= 0.6
    return img


def _tex_wall_paint(rng, n):
    _, v = _grid(n)  # one 3 m tile spans floor to above the ceiling: v = z / 3
    img = _rgb((0.80, 0.78, 0.72), (n, n)) + (0.035 * _fft_noise(rng, n, 0.6) + 0.05 * _fft_noise(rng, n, 1.8))[..., None]
    img[(v > 0.0) & (v < 0.033)] = (0.25, 0.22, 0.20)  # skirting board, 10 cm
    img[np.abs(v - 0.33) < 0.006] *= 0.75  # chair rail at 1 m
    return img


def _tex_ceiling(rng, n):
    u, v = _grid(n)
    img = _rgb((0.86, 0.86, 0.84), (n, n)) + 0.04 * _fft_noise(rng, n, 0.3)[..., None]
    grid = (((u * 4) % 1.0) < 0.02) | (((v * 4) % 1.0) < 0.02)
    img[grid] = (0.55, 0.55, 0.55)
    lamp = (np.abs(u - 0.375) < 0.1) & (np.abs(v - 0.375) < 0.1)
    img[lamp] = (1.0, 1.0, 0.97)
    return img


def _tex_wood(rng, n):
    grain = _fft_noise(rng, n, 1.4, aniso=(1.0, 0.08))
    img = np.stack([0.55 + 0.08 * grain, 0.38 + 0.06 * grain, 0.22 + 0.04 * grain], -1)
    return img.astype(np.float32) + 0.02 * _fft_noise(rng, n, 0.5)[..., None]


def _tex_frame(rng, n):
    return _rgb((0.72, 0.72, 0.74), (n, n)) + 0.03 * _fft_noise(rng, n, 1.0)[..., None]


def _tex_fabric(rng, n):
    u, v = _grid(n)
    weave = 0.04 * np.sin(u * 2 * np.pi * 64) * np.sin(v * 2 * np.pi * 64)
    img = _rgb((0.7, 0.7, 0.7), (n, n)) + (weave + 0.06 * _fft_noise(rng, n, 1.0))[..., None]
    return img


def _tex_poster(rng, n):
    u, v = _grid(n)
    img = _rgb((0.92, 0.91, 0.88), (n, n))
    for _ in range(14):  # coloured blocks and "text" lines on a 1 m tile
        x0, y0 = rng.random(2)
        w, h = rng.uniform(0.05, 0.35, 2)
        col = rng.uniform(0.05, 0.95, 3)
        m = (((u - x0) % 1.0) < w) & (((v - y0) % 1.0) < h)
        img[m] = col
    text = ((v * 40) % 1.0 < 0.3) & (np.sin(u * 400 + 3 * np.floor(v * 40)) > 0.2) & (u % 0.5 > 0.1)
    img[text] *= 0.35
    return img + 0.02 * _fft_noise(rng, n, 0.8)[..., None]


MATERIALS: tuple[Material, ...] = (
    Material("asphalt", 4.0, 0.16, _tex_asphalt),
    Material("lane_marking", 2.0, 0.55, _tex_marking),
    Material("kerb", 2.0, 0.30, _tex_kerb),
    Material("paving", 2.4, 0.26, _tex_paving),
    Material("grass", 6.0, 0.42, _tex_grass),
    Material("dirt", 8.0, 0.30, _tex_dirt),
    Material("plaster", 3.0, 0.45, _tex_plaster),
    Material("brick", 3.0, 0.35, _tex_brick),
    Material("concrete_panel", 3.0, 0.40, _tex_concrete_panel),
    Material("shopfront", 3.0, 0.20, _tex_shopfront),
    Material("car_paint", 3.0, 0.50, _tex_car_paint),
    Material("car_glass", 2.0, 0.08, _tex_car_glass),
    Material("rubber", 1.0, 0.05, _tex_rubber),
    Material("metal", 2.0, 0.45, _tex_metal),
    Material("sign", 0.75, 0.95, _tex_sign),
    Material("bark", 1.5, 0.30, _tex_bark),
    Material("foliage", 2.0, 0.40, _tex_foliage),
    Material("concrete", 2.0, 0.35, _tex_concrete),
    Material("floor", 2.4, 0.30, _tex_floor),
    Material("wall_paint", 3.0, 0.60, _tex_wall_paint),
    Material("ceiling", 2.4, 0.65, _tex_ceiling),
    Material("wood", 1.2, 0.40, _tex_wood),
    Material("door_frame", 1.0, 0.50, _tex_frame),
    Material("fabric", 1.0, 0.30, _tex_fabric),
    Material("poster", 1.0, 0.55, _tex_poster),
)
MAT: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}

MACRO_TILE_M = 11.3
"""World size of the large-scale brightness variation laid over every material."""


@dataclass
class TextureAtlas:
    """All material tiles in one image (1-texel periodic border per tile, for bilinear lookups),
    plus a blurred copy used where a pixel covers many texels (a two-level mip map)."""

    sharp: np.ndarray
    """(rows, TEXTURE_SIZE + 2, 3) float32 RGB in [0, 1]."""
    blurred: np.ndarray
    """Same shape, low-pass filtered per tile."""
    macro: np.ndarray
    """(TEXTURE_SIZE + 2, TEXTURE_SIZE + 2) float32 multiplicative brightness, about 1."""
    row0: np.ndarray
    """(num_materials,) float32 first texel row of each material's tile (after the border)."""
    inv_tile_m: np.ndarray
    """(num_materials,) float32 1 / tile_m."""


def _pad_wrap(tile: np.ndarray) -> np.ndarray:
    return np.pad(tile, ((1, 1), (1, 1)) + ((0, 0),) * (tile.ndim - 2), mode="wrap")


def _blur_periodic(tile: np.ndarray, sigma_texels: float) -> np.ndarray:
    """Gaussian blur of a periodic tile (padded periodically: OpenCV filters have no wrap mode)."""
    import cv2

    p = int(np.ceil(4 * sigma_texels))
    padded = np.pad(tile, ((p, p), (p, p), (0, 0)), mode="wrap")
    return cv2.GaussianBlur(padded, (0, 0), sigma_texels)[p:-p, p:-p]


def build_atlas(rng: np.random.Generator, n: int = TEXTURE_SIZE) -> TextureAtlas:
    sharp, blurred, row0 = [], [], []
    for i, m in enumerate(MATERIALS):
        tile = np.clip(m.make(rng, n), 0.0, 1.0).astype(np.float32)
        sharp.append(_pad_wrap(tile))
        blurred.append(_pad_wrap(_blur_periodic(tile, 3.0)))
        row0.append(i * (n + 2) + 1)
    macro = 1.0 + 0.16 * np.tanh(_fft_noise(rng, n, 2.2))
    return TextureAtlas(
        sharp=np.concatenate(sharp, 0),
        blurred=np.concatenate(blurred, 0),
        macro=_pad_wrap(macro.astype(np.float32)),
        row0=np.asarray(row0, np.float32),
        inv_tile_m=np.asarray([1.0 / m.tile_m for m in MATERIALS], np.float32),
    )
