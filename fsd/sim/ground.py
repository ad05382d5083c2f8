"""Gently sloped ground: a smooth height field with z = 0 under the sensor, and its ray intersection."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsd.sim.config import SimConfig


@dataclass(frozen=True)
class HeightField:
    """Ground height h(x, y) = g . (x, y) + sum_k A_k sin(k_k . (x, y) + phi_k) - sum_k A_k sin(phi_k).

    tilt: [2] plane gradient; amp: [K] metres; wavevec: [K, 2] rad/m; phase: [K] rad. h(0, 0) = 0.
    """

    tilt: np.ndarray
    amp: np.ndarray
    wavevec: np.ndarray
    phase: np.ndarray

    @staticmethod
    def flat() -> HeightField:
        return HeightField(np.zeros(2), np.zeros(0), np.zeros((0, 2)), np.zeros(0))

    @staticmethod
    def sample(rng: np.random.Generator, cfg: SimConfig, num_waves: int = 3) -> HeightField:
        tilt = rng.uniform(-cfg.ground_tilt, cfg.ground_tilt, 2)
        amp = rng.uniform(*cfg.ground_amplitude_m, num_waves) / num_waves
        wavelength = rng.uniform(*cfg.ground_wavelength_m, num_waves)
        theta = rng.uniform(-np.pi, np.pi, num_waves)
        wavevec = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        return HeightField(tilt, amp, wavevec, rng.uniform(-np.pi, np.pi, num_waves))

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height [...] at xy positions [...] (metres)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = self.tilt[0] * x + self.tilt[1] * y - float((self.amp * np.sin(self.phase)).sum())
        for a, (kx, ky), p in zip(self.amp, self.wavevec, self.phase, strict=True):
            h = h + a * np.sin(kx * x + ky * y + p)
        return h

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/dx, dh/dy), each shaped like x."""
        gx = np.full(np.shape(x), self.tilt[0], dtype=np.float64)
        gy = np.full(np.shape(x), self.tilt[1], dtype=np.float64)
        for a, (kx, ky), p in zip(self.amp, self.wavevec, self.phase, strict=True):
            c = a * np.cos(kx * x + ky * y + p)
            gx = gx + c * kx
            gy = gy + c * ky
        return gx, gy

    def normals(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Upward unit normals [N, 3]."""
        gx, gy = self.gradient(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def bounds(self, radius: float) -> tuple[float, float]:
        """Bounds (hmin, hmax) of the height within a disc of the given radius around the origin."""
        c = float((self.amp * np.sin(self.phase)).sum())
        spread = float(np.hypot(*self.tilt)) * radius + float(self.amp.sum())
        return -spread - c, spread - c

    def height_and_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h, dh/dx, dh/dy) at xy positions, sharing one phase evaluation."""
        h = self.tilt[0] * x + self.tilt[1] * y - float((self.amp * np.sin(self.phase)).sum())
        gx = np.full(np.shape(x), self.tilt[0], dtype=np.float64)
        gy = np.full(np.shape(x), self.tilt[1], dtype=np.float64)
        for a, (kx, ky), p in zip(self.amp, self.wavevec, self.phase, strict=True):
            arg = kx * x + ky * y + p
            h = h + a * np.sin(arg)
            c = a * np.cos(arg)
            gx = gx + c * kx
            gy = gy + c * ky
        return h, gx, gy

    def intersect(
        self, origin: np.ndarray, dirs: np.ndarray, max_range: float, newton: int = 4
    ) -> np.ndarray:
        """First crossing of rays with the ground: t [R] (inf where the ray stays above within max_range).

        The root of f(t) = o_z + t d_z - h(o_xy + t d_xy) is bracketed between the planes z = hmax and
        z = hmin (f >= 0 and f <= 0 there); safeguarded Newton steps from the flat-ground solution refine
        it, and the rare rays that have not converged (grazing ones) fall back to Illinois regula falsi.
        origin: [3] with f(0) > 0; dirs: [R, 3] unit.
        """
        hmin, hmax = self.bounds(max_range + float(np.hypot(origin[0], origin[1])))
        dz = dirs[:, 2]
        with np.errstate(divide="ignore"):
            t_lo = np.where(dz < 0, (origin[2] - hmax) / -dz, 0.0)
            t_hi = np.where(dz < 0, (origin[2] - hmin) / -dz, max_range)
        t_lo = np.clip(t_lo, 0.0, max_range)
        t_hi = np.clip(t_hi, 0.0, max_range)

        def f(t: np.ndarray, d: np.ndarray) -> np.ndarray:
            p = origin[None, :] + t[:, None] * d
            return p[:, 2] - self.height(p[:, 0], p[:, 1])

        out = np.full(len(dirs), np.inf)
        f_hi = f(t_hi, dirs)
        idx = np.nonzero(f_hi <= 0.0)[0]
        if len(idx) == 0:
            return out
        d = dirs[idx]
        a, b = t_lo[idx], t_hi[idx]
        with np.errstate(divide="ignore"):
            t = np.where(d[:, 2] < 0, origin[2] / -d[:, 2], 0.5 * (a + b))
        t = np.clip(t, a, b)
        for _ in range(newton):
            p = origin[None, :] + t[:, None] * d
            h, gx, gy = self.height_and_gradient(p[:, 0], p[:, 1])
            ft = p[:, 2] - h
            a = np.where(ft > 0, t, a)
            b = np.where(ft > 0, b, t)
            slope = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
            step = np.where(slope < 0, ft / np.where(slope < 0, slope, -1.0), np.inf)
            t_new = t - step
            t = np.where((t_new > a) & (t_new < b), t_new, 0.5 * (a + b))
        ft = f(t, d)
        bad = np.nonzero(np.abs(ft) > 1e-6)[0]
        if len(bad):
            t[bad] = self._illinois(f, d[bad], a[bad], b[bad])
        out[idx] = t
        return out

    @staticmethod
    def _illinois(f, d: np.ndarray, a: np.ndarray, b: np.ndarray, iters: int = 30) -> np.ndarray:
        """Bracketed root refinement (Illinois regula falsi) of f(t, d) on [a, b] with f(a) >= 0 >= f(b)."""
        fa, fb = f(a, d), f(b, d)
        side = np.zeros(len(a), dtype=np.int8)
        c = a
        for _ in range(iters):
            denom = fb - fa
            c = np.where(denom != 0, (a * fb - b * fa) / np.where(denom != 0, denom, 1.0), 0.5 * (a + b))
            fc = f(c, d)
            pos = fc > 0  # root in [c, b]
            a = np.where(pos, c, a)
            b = np.where(pos, b, c)
            fa_new = np.where(pos, fc, fa)
            fb_new = np.where(pos, fb, fc)
            # Illinois: halve the stale end's value when the same end is kept twice in a row.
            fb_new = np.where(pos & (side == 1), fb_new * 0.5, fb_new)
            fa_new = np.where(~pos & (side == -1), fa_new * 0.5, fa_new)
            side = np.where(pos, 1, -1).astype(np.int8)
            fa, fb = fa_new, fb_new
        return c
