"""Textures for synthetic scenes: scikit-image's bundled photographs and procedural patterns.

A :class:`Texture` is a square float64 RGB image in ``[0, 1]`` whose side is a power of two,
sampled bilinearly at texture coordinates ``(u, v)`` with wrap-around: ``u`` runs along the
columns, ``v`` along the rows, one unit is one repeat of the image and texel centres sit at
``((i + 0.5) / size)``. A mip pyramid (2x2 box filter, wrap-aware) is built on first use, so a
renderer can pick a level from the pixel footprint and avoid texture aliasing.

Everything is deterministic: procedural textures are functions of their seed, photographs are
read from the files shipped inside scikit-image (never downloaded).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from .._optional import require

__all__ = [
    "SAMPLE_IMAGES",
    "Texture",
    "image_texture",
    "noise_texture",
    "checker_texture",
    "constant_texture",
    "random_texture",
]

# Images whose files ship inside scikit-image itself (the others need pooch and a download).
SAMPLE_IMAGES: tuple[str, ...] = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "hubble_deep_field",
    "immunohistochemistry",
    "brick",
    "grass",
    "gravel",
    "camera",
    "moon",
    "coins",
    "page",
    "text",
)


class Texture:
    """A square RGB texture with a lazily built mip pyramid.

    Args:
        image: shape `(S, S, 3)`: RGB values in ``[0, 1]``; ``S`` a power of two (1 allowed).
        name: a label for reprs and debugging.

    Raises:
        ValueError: if the image is not square, not a power of two, not RGB or outside ``[0, 1]``.
    """

    def __init__(self, image: np.ndarray, *, name: str = "texture") -> None:
        image = np.asarray(image, dtype=np.float64)
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] != image.shape[1]:
            raise ValueError(f"image: expected shape (S, S, 3), got {image.shape}")
        size = image.shape[0]
        if size & (size - 1):
            raise ValueError(f"image: expected a power-of-two side, got {size}")
        if not np.isfinite(image).all() or image.min() < 0.0 or image.max() > 1.0:
            raise ValueError("image: expected finite values in [0, 1]")
        self.name = name
        self._levels: list[np.ndarray] = [np.ascontiguousarray(image)]

    def __repr__(self) -> str:
        return f"Texture({self.name!r}, size={self.size})"

    @property
    def size(self) -> int:
        """Side of the finest level in texels."""
        return self._levels[0].shape[0]

    @property
    def image(self) -> np.ndarray:
        """Shape `(S, S, 3)`: the finest level."""
        return self._levels[0]

    @property
    def num_levels(self) -> int:
        """Number of mip levels, ``log2(S) + 1`` (level 0 is the full image, the last is 1x1)."""
        return int(math.log2(self.size)) + 1

    def level(self, k: int) -> np.ndarray:
        """Mip level ``k`` of shape `(S / 2^k, S / 2^k, 3)`, each texel the mean of a 2x2 block."""
        while len(self._levels) <= k:
            prev = self._levels[-1]
            self._levels.append(0.25 * (prev[0::2, 0::2] + prev[1::2, 0::2] + prev[0::2, 1::2] + prev[1::2, 1::2]))
        return self._levels[k]

    def sample(self, uv: np.ndarray, level: np.ndarray | float | None = None) -> np.ndarray:
        """Sample the texture bilinearly with wrap-around, trilinearly between mip levels.

        Args:
            uv: shape `(N, 2)`: texture coordinates, any real values (wrapped to ``[0, 1)``).
            level: shape `(N,)` or scalar: mip level per sample (0 = finest, clamped to the
                pyramid); ``None`` samples level 0.

        Returns:
            shape `(N, 3)`: RGB values in ``[0, 1]``.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if level is None:
            return _bilinear_wrap(self._levels[0], uv)
        if len(uv) == 0:
            return np.zeros((0, 3))
        lev = np.clip(np.broadcast_to(np.asarray(level, dtype=np.float64), (uv.shape[0],)), 0.0, self.num_levels - 1)
        base = np.floor(lev).astype(np.int64)
        frac = (lev - base)[:, None]
        out = np.empty((uv.shape[0], 3))
        for k in range(int(base.min()), int(base.max()) + 1):
            sel = np.flatnonzero(base == k)
            if len(sel) == 0:
                continue
            fine = _bilinear_wrap(self.level(int(k)), uv[sel])
            if k + 1 < self.num_levels:
                coarse = _bilinear_wrap(self.level(int(k) + 1), uv[sel])
                fine = fine + frac[sel] * (coarse - fine)
            out[sel] = fine
        return out


def _bilinear_wrap(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    size = image.shape[0]
    flat = image.reshape(-1, 3)
    x = uv[:, 0] * size - 0.5
    y = uv[:, 1] * size - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    # Wrapping the integer corners (not the coordinates) keeps the interpolation seamless;
    # sizes are powers of two, so the wrap is a bit mask.
    mask = size - 1
    ix0 = x0.astype(np.int64) & mask
    iy0 = (y0.astype(np.int64) & mask) * size
    ix1 = (ix0 + 1) & mask
    iy1 = ((iy0 // size + 1) & mask) * size
    top = np.take(flat, iy0 + ix0, axis=0) * (1.0 - fx) + np.take(flat, iy0 + ix1, axis=0) * fx
    bottom = np.take(flat, iy1 + ix0, axis=0) * (1.0 - fx) + np.take(flat, iy1 + ix1, axis=0) * fx
    return np.clip(top * (1.0 - fy) + bottom * fy, 0.0, 1.0)


def _check_size(size: int) -> int:
    size = int(size)
    if size < 1 or size & (size - 1):
        raise ValueError(f"size: expected a positive power of two, got {size}")
    return size


@functools.lru_cache(maxsize=32)
def _load_sample(name: str, size: int) -> np.ndarray:
    purpose = "the sample-image textures of synthetic scenes"
    sk_data = require("skimage.data", extra="synthetic", purpose=purpose)
    sk_transform = require("skimage.transform", extra="synthetic", purpose=purpose)

    image = np.asarray(getattr(sk_data, name)())
    image = image.astype(np.float64) / (255.0 if image.dtype == np.uint8 else max(float(image.max()), 1.0))
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    image = image[:, :, :3]
    side = min(image.shape[:2])
    top = (image.shape[0] - side) // 2
    left = (image.shape[1] - side) // 2
    image = image[top:top + side, left:left + side]
    image = sk_transform.resize(image, (size, size), order=1, anti_aliasing=True, mode="reflect")
    image = np.clip(image, 0.0, 1.0)
    image.setflags(write=False)
    return image


def image_texture(name: str, *, size: int = 256, tint: Sequence[float] | None = None) -> Texture:
    """A texture from one of scikit-image's bundled sample images.

    The image is centre-cropped to a square and resized (anti-aliased) to ``size``; greyscale
    images become grey RGB. Photographs do not tile, so wrap-around shows a seam.

    Args:
        name: one of :data:`SAMPLE_IMAGES`.
        size: side in texels, a power of two.
        tint: optional RGB multiplier in ``[0, 1]`` (colours greyscale images).

    Returns:
        The texture.

    Raises:
        ValueError: for an unknown name, a bad size or tint.

    >>> image_texture("astronaut", size=64).image.shape
    (64, 64, 3)
    """
    if name not in SAMPLE_IMAGES:
        raise ValueError(f"name: expected one of {SAMPLE_IMAGES}, got {name!r}")
    image = _load_sample(name, _check_size(size))
    if tint is not None:
        tint_arr = np.asarray(tint, dtype=np.float64)
        if tint_arr.shape != (3,) or tint_arr.min() < 0.0 or tint_arr.max() > 1.0:
            raise ValueError(f"tint: expected 3 values in [0, 1], got {tint}")
        image = image * tint_arr
    return Texture(image, name=name)


def _value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    # Random values on a periodic `cells x cells` lattice, smoothstep-interpolated, so that the
    # field tiles exactly when `cells` divides `size`.
    lattice = rng.random((cells, cells))
    coords = (np.arange(size) + 0.5) * cells / size
    i0 = np.floor(coords).astype(np.int64)
    f = coords - i0
    f = f * f * (3.0 - 2.0 * f)
    i0 = np.mod(i0, cells)
    i1 = np.mod(i0 + 1, cells)
    rows = lattice[i0] * (1.0 - f)[:, None] + lattice[i1] * f[:, None]
    return rows[:, i0] * (1.0 - f)[None, :] + rows[:, i1] * f[None, :]


def noise_texture(
    seed: int,
    *,
    size: int = 256,
    octaves: int = 6,
    base_cells: int = 4,
    persistence: float = 0.7,
    colorful: bool = True,
) -> Texture:
    """Tileable multi-octave value noise (fractal, Perlin-like), coloured by seed.

    Octave ``k`` has ``base_cells * 2^k`` lattice cells per side and weight ``persistence^k``.
    One noise field blends two random colours, a second one modulates the brightness (each
    field stretched to ``[0, 1]`` first).

    Args:
        seed: random seed; equal seeds give identical textures.
        size: side in texels, a power of two.
        octaves: number of octaves (at least 1); finer octaves than one texel are dropped.
        base_cells: lattice cells per side of the coarsest octave, a power of two.
        persistence: amplitude ratio between consecutive octaves, in ``(0, 1]``.
        colorful: random colours if true, grey otherwise.

    Returns:
        The texture.

    Raises:
        ValueError: for bad sizes, octaves or persistence.

    >>> noise_texture(0, size=32).image.shape
    (32, 32, 3)
    """
    size = _check_size(size)
    base_cells = _check_size(base_cells)
    if int(octaves) < 1:
        raise ValueError(f"octaves: expected at least 1, got {octaves}")
    if not 0.0 < float(persistence) <= 1.0:
        raise ValueError(f"persistence: expected a value in (0, 1], got {persistence}")
    rng = np.random.default_rng(seed)
    fields = np.zeros((2, size, size))
    for field in fields:
        amplitude = 1.0
        for k in range(int(octaves)):
            cells = base_cells * 2**k
            if cells > size:
                break
            field += amplitude * _value_noise(rng, size, cells)
            amplitude *= float(persistence)
        field -= field.min()
        field /= max(float(field.max()), 1e-12)
    if colorful:
        first, second = rng.random(3), rng.random(3)
        if np.linalg.norm(first - second) < 0.6:
            second = 1.0 - first
    else:
        first, second = np.zeros(3), np.ones(3)
    image = first + (second - first) * fields[0][:, :, None]
    image = image * (0.5 + 0.5 * fields[1])[:, :, None]
    return Texture(image, name=f"noise{seed}")


def checker_texture(
    *,
    size: int = 256,
    squares: int = 8,
    colors: Sequence[Sequence[float]] = ((0.1, 0.1, 0.1), (0.9, 0.9, 0.9)),
) -> Texture:
    """A checkerboard of ``squares x squares`` cells in two colours (tiles seamlessly when even).

    Args:
        size: side in texels, a power of two, at least ``squares``.
        squares: cells per side; even for a seamless wrap.
        colors: two RGB colours in ``[0, 1]``.

    Returns:
        The texture.

    Raises:
        ValueError: for a bad size, square count or colours.
    """
    size = _check_size(size)
    if int(squares) < 1 or int(squares) > size:
        raise ValueError(f"squares: expected 1..{size}, got {squares}")
    pair = np.asarray(colors, dtype=np.float64)
    if pair.shape != (2, 3):
        raise ValueError(f"colors: expected two RGB colours, shape (2, 3), got {pair.shape}")
    cell = (np.arange(size) * int(squares)) // size
    parity = (cell[:, None] + cell[None, :]) % 2
    return Texture(pair[parity], name=f"checker{squares}")


def constant_texture(color: Sequence[float]) -> Texture:
    """A uniform texture (a single texel), for closed-form shading checks.

    Args:
        color: RGB in ``[0, 1]``.

    Raises:
        ValueError: if ``color`` is not three values in ``[0, 1]``.
    """
    rgb = np.asarray(color, dtype=np.float64)
    if rgb.shape != (3,):
        raise ValueError(f"color: expected 3 values, got shape {rgb.shape}")
    return Texture(rgb.reshape(1, 1, 3), name="constant")


def random_texture(seed: int, *, size: int = 256, checker_share: float = 0.1) -> Texture:
    """A texture drawn by seed: a sample photograph (greyscale ones tinted), noise or checkers.

    Photographs and noise keep their default proportions (55 : 35) in the share left by the checkers.
    Checkers have 8, 16 or 32 squares per tile, so many of them are finer than a 1/4-resolution feature
    map resolves: a larger ``checker_share`` makes harder training scenes.

    Args:
        seed: random seed; equal seeds give identical textures.
        size: side in texels, a power of two.
        checker_share: probability of checkers, in [0, 1]; the default 0.1 draws exactly the textures
            of earlier releases.

    Returns:
        The texture.

    Raises:
        ValueError: for a ``checker_share`` outside [0, 1].
    """
    if not 0.0 <= float(checker_share) <= 1.0:
        raise ValueError(f"checker_share: expected a probability in [0, 1], got {checker_share!r}")
    # For the default share these are exactly 0.55 and 0.9, the thresholds of earlier releases.
    image_below, noise_below = 0.55 / 0.9 * (1.0 - checker_share), 1.0 - checker_share
    rng = np.random.default_rng(seed)
    kind = rng.random()
    if kind < image_below:
        name = SAMPLE_IMAGES[int(rng.integers(len(SAMPLE_IMAGES)))]
        tint = 0.45 + 0.55 * rng.random(3)
        return image_texture(name, size=size, tint=tint)
    if kind < noise_below:
        return noise_texture(int(rng.integers(2**31)), size=size, persistence=float(rng.uniform(0.6, 0.85)))
    dark, light = 0.05 + 0.3 * rng.random(3), 0.6 + 0.4 * rng.random(3)
    return checker_texture(size=size, squares=int(2 ** rng.integers(3, 6)), colors=(dark, light))
