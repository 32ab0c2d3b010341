"""Procedural textures (float32, deterministic): palettes, value noise, patches and spots.

Textures are defined in surface coordinates; :mod:`dynamicverse.synthetic.render` evaluates
them where a ray hits a surface and turns pattern values into colours with
:func:`palette_tables` and :func:`pattern_colours`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynamicverse.synthetic._common import STREAM_TEXTURE, random_stream


@dataclass
class Palette:
    """Four colours (RGB in [0, 1]) a procedural texture mixes."""

    a: np.ndarray
    b: np.ndarray
    patch: np.ndarray
    spot: np.ndarray


def random_palette(rng: np.random.Generator) -> Palette:
    def colour(lo: float, hi: float) -> np.ndarray:
        hue = rng.uniform(0, 1)
        # A saturated hue, scaled into [lo, hi] brightness.
        rgb = np.clip(np.abs(((hue * 6 + np.array([0.0, 4.0, 2.0])) % 6) - 3) - 1, 0, 1)
        return lo + (hi - lo) * (0.25 + 0.75 * rgb)

    return Palette(a=colour(0.05, 0.35), b=colour(0.55, 1.0), patch=colour(0.2, 0.95), spot=colour(0.0, 1.0) * rng.choice([0.15, 1.0]))


class Texture:
    """Value-noise tables of one scene: multi-octave noise, sharp patches and spots."""

    def __init__(self, seed: int):
        rng = random_stream(seed, STREAM_TEXTURE)
        t2 = rng.random((256, 256), dtype=np.float32)
        # quad[(i << 8) | j] = lattice values at (i, j), (i+1, j), (i, j+1), (i+1, j+1)
        right = np.roll(t2, -1, axis=0)
        self.quad = np.stack([t2, right, np.roll(t2, -1, axis=1), np.roll(right, -1, axis=1)], axis=-1).reshape(-1, 4).copy()
        self.t3 = rng.random(64 * 64 * 64, dtype=np.float32)
        self.spot = rng.random((256 * 256, 4), dtype=np.float32)  # per cell: jitter x, y, radius, kind

    @staticmethod
    def _fade(x: np.ndarray) -> np.ndarray:
        return x * x * (np.float32(3) - np.float32(2) * x)

    def noise2(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """2D value noise in [0, 1] (smoothstep-interpolated lattice values, period 256)."""
        fa, fb = np.floor(a), np.floor(b)
        sa, sb = self._fade(a - fa), self._fade(b - fb)
        cell = ((fa.astype(np.intp) & 255) << 8) | (fb.astype(np.intp) & 255)
        v = self.quad.take(cell, axis=0)  # the cell's four corner values in one gather
        v00, v10, v01, v11 = v[:, 0], v[:, 1], v[:, 2], v[:, 3]
        top = v00 + sa * (v10 - v00)
        bot = v01 + sa * (v11 - v01)
        return top + sb * (bot - top)

    def noise3(self, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        fl = [np.floor(x) for x in (a, b, c)]
        s = [self._fade(x - f) for x, f in zip((a, b, c), fl)]
        i = [f.astype(np.intp) & 63 for f in fl]
        i1 = [(x + 1) & 63 for x in i]
        t = self.t3

        def val(x, y, z):
            return t.take((x << 12) + (y << 6) + z)

        def lerp(p, q, w):
            return p + w * (q - p)

        x0 = lerp(lerp(val(i[0], i[1], i[2]), val(i1[0], i[1], i[2]), s[0]), lerp(val(i[0], i1[1], i[2]), val(i1[0], i1[1], i[2]), s[0]), s[1])
        x1 = lerp(lerp(val(i[0], i[1], i1[2]), val(i1[0], i[1], i1[2]), s[0]), lerp(val(i[0], i1[1], i1[2]), val(i1[0], i1[1], i1[2]), s[0]), s[1])
        return lerp(x0, x1, s[2])

    def spots(self, a: np.ndarray, b: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
        """Sharp-edged discs on a jittered grid of ``cell`` metres: (inside mask, dark flag)."""
        a = a * np.float32(1.0 / cell)
        b = b * np.float32(1.0 / cell)
        fa, fb = np.floor(a), np.floor(b)
        h = ((fa.astype(np.intp) & 255) << 8) + (fb.astype(np.intp) & 255)
        params = self.spot.take(h, axis=0)
        jx, jy, rad, kind = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
        da = a - fa - (np.float32(0.3) + np.float32(0.4) * jx)
        db = b - fb - (np.float32(0.3) + np.float32(0.4) * jy)
        r = np.float32(0.12) + np.float32(0.16) * rad
        inside = (da * da + db * db < r * r) & (kind < np.float32(0.45))
        return inside, kind < np.float32(0.2)

    def pattern(self, a, b, footprint, freq: float, octaves: int = 4, spot_cell: float = 0.5):
        """Texture pattern of a 2D surface at surface coordinates ``a``, ``b`` (metres, float32).

        ``footprint``: approximate size of the pixel on the surface (metres); octaves finer
        than about two pixels fade to their mean (a cheap, deterministic mip-mapping).

        Returns:
            ``(n, category)``: (N,) float32 noise value in [0, 1] and (N,) int32 category:
            0 = plain noise, 1 = sharp-edged patch, 2 = bright spot, 3 = dark spot.
        """
        total = np.full(a.shape, 0.5, dtype=np.float32)
        amp = np.float32(0.5)
        f = np.float32(freq)
        for o in range(octaves):
            w = np.clip(np.float32(2) - np.float32(4) * f * footprint, 0, 1)
            off = np.float32(31.7 * o)
            live = np.flatnonzero(w)
            if live.size == 0:
                break  # finer octaves have even smaller weights
            if live.size < 0.6 * w.size:  # evaluate only where the octave is not faded out
                total[live] += (amp * w[live]) * (self.noise2(a[live] * f + off, b[live] * f - off) - np.float32(0.5))
            else:
                total += (amp * w) * (self.noise2(a * f + off, b * f - off) - np.float32(0.5))
            amp *= np.float32(0.78)
            f *= np.float32(2.0)
        n = np.clip(np.float32(0.5) + np.float32(2.2) * (total - np.float32(0.5)), 0, 1)
        g = np.float32(0.6 * freq)
        patch = self.noise2(a * g + np.float32(101.3), b * g + np.float32(57.1)) > np.float32(0.66)
        spot, dark = self.spots(a, b, spot_cell)
        category = patch.astype(np.int32)
        category[spot] = 2
        category[spot & dark] = 3
        return n, category


def palette_tables(palettes: list[Palette], shades) -> tuple[np.ndarray, np.ndarray]:
    """(4 P, 3) float32 ``base`` and ``slope`` so that the colour of pattern ``(n, category)`` on
    palette ``p`` is ``base[4 p + category] + n * slope[4 p + category]`` (shading folded in)."""
    base, slope = [], []
    for pal, sh in zip(palettes, shades):
        base += [pal.a * sh, 0.45 * pal.patch * sh, pal.spot * sh, np.full(3, 0.06) * sh]
        slope += [(pal.b - pal.a) * sh, 0.55 * pal.patch * sh, np.zeros(3), np.zeros(3)]
    return np.asarray(base, dtype=np.float32), np.asarray(slope, dtype=np.float32)


def pattern_colours(n: np.ndarray, index: np.ndarray, tables) -> np.ndarray:
    base, slope = tables
    return base.take(index, axis=0) + n[:, None] * slope.take(index, axis=0)
