"""Spinning multi-beam LiDAR models: elevation tables, azimuth resolution and per-frame randomisation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsd.sim.config import TWIN_LIDAR_MOUNTS, SimConfig

#: VLP-32C-like elevation table (degrees): dense around the horizon, sparse towards -25 and +15.
VLP32_ELEVATIONS_DEG = np.array(
    [-25.0, -15.64, -11.31, -8.84, -7.25, -6.15, -5.33, -4.67, -4.0, -3.67, -3.33, -3.0, -2.67, -2.33, -2.0]
    + [-1.67, -1.33, -1.0, -0.67, -0.33, 0.0, 0.33, 0.67, 1.0, 1.33, 1.67, 2.33, 3.33, 4.67, 7.0, 10.33, 15.0]
)
#: HDL-64E-like table: an upper block of 32 beams +2..-8.33 deg and a lower block -8.83..-24.9 deg.
HDL64_ELEVATIONS_DEG = np.concatenate([np.linspace(-24.9, -8.83, 32), np.linspace(-8.33, 2.0, 32)])
#: 128-beam table, uniform -25..+15 deg (Ouster / Hesai 128-beam class).
OS128_ELEVATIONS_DEG = np.linspace(-25.0, 15.0, 128)
#: HDL-32E-like table (nuScenes LIDAR_TOP): uniform -30.67..+10.67 deg.
HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)

#: Two stacked VLP-32C, both upright: the second sensor's beams fall half a step (0.17 deg) above the
#: first's, so the 64 beams interleave around the horizon (SimConfig.twin_lidar "stacked", the default).
VLP32X2_ELEVATIONS_DEG = np.sort(np.concatenate([VLP32_ELEVATIONS_DEG, VLP32_ELEVATIONS_DEG + 0.17]))
#: The Argoverse 1 and 2 rig (SimConfig.twin_lidar "inverted"): the lower VLP-32C is mounted upside down (its
#: calibration rotates it 180 degrees about a horizontal axis), so its beams point -15..+25 deg; its sparse
#: beams look up at facades and crowns, where the upright one's look down at the road. It sits about 0.11 m
#: below the upper one; with one origin, the half-step offset stands in for that.
VLP32X2_INVERTED_ELEVATIONS_DEG = np.sort(np.concatenate([VLP32_ELEVATIONS_DEG, 0.17 - VLP32_ELEVATIONS_DEG]))

#: Styles in the order of SimConfig.style_probs (a 4-value style_probs draws among the first four only).
STYLES: tuple[str, ...] = ("vlp32", "hdl64", "os128", "hdl32", "vlp32x2")
_TABLES = {
    "vlp32": VLP32_ELEVATIONS_DEG,
    "hdl64": HDL64_ELEVATIONS_DEG,
    "os128": OS128_ELEVATIONS_DEG,
    "hdl32": HDL32_ELEVATIONS_DEG,
    "vlp32x2": VLP32X2_ELEVATIONS_DEG,
}
#: Native azimuth steps per revolution (inclusive integer range) of each style.
_AZIMUTH_STEPS = {
    "vlp32": (1024, 2048),
    "hdl64": (1800, 2100),
    "os128": (1024, 2048),
    "hdl32": (1000, 1200),
    "vlp32x2": (1024, 2048),
}


@dataclass(frozen=True)
class SensorSetup:
    """One frame's sensor: mount, beams, resolution and return model.

    elevations: [E] float64 radians, sorted ascending; azimuth_steps columns start at azimuth_offset and
    step 2 pi / azimuth_steps counter-clockwise from +x. The sensor sits at (0, 0, mount_height).
    """

    style: str
    mount_height: float
    elevations: np.ndarray
    azimuth_steps: int
    azimuth_offset: float
    range_noise: float
    dropout: float
    min_signal: float
    intensity_scale: float
    intensity_noise: float

    @property
    def num_beams(self) -> int:
        return len(self.elevations)

    @property
    def num_rays(self) -> int:
        return self.num_beams * self.azimuth_steps

    @property
    def origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.mount_height])

    def azimuths(self) -> np.ndarray:
        """Column azimuths [A] float64 radians in [-pi, pi)."""
        az = self.azimuth_offset + np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        return (az + np.pi) % (2 * np.pi) - np.pi

    def directions(self) -> np.ndarray:
        """Unit ray directions [A * E, 3] float64, ray index = column * E + beam."""
        az = self.azimuths()[:, None]  # [A, 1]
        el = self.elevations[None, :]  # [1, E]
        d = np.stack(
            [
                np.cos(el) * np.cos(az),
                np.cos(el) * np.sin(az),
                np.broadcast_to(np.sin(el), (len(az), el.shape[1])),
            ],
            axis=-1,
        )  # [A, E, 3]
        return d.reshape(-1, 3)


def sample_sensor(rng: np.random.Generator, cfg: SimConfig) -> SensorSetup:
    """Draw one frame's sensor from the config's distributions."""
    if cfg.sensor == "random":
        probs = np.asarray(cfg.style_probs, dtype=np.float64)
        if not 1 <= len(probs) <= len(STYLES):
            raise ValueError(f"style_probs: {len(probs)} values for {len(STYLES)} styles {STYLES}")
        style = STYLES[int(rng.choice(len(probs), p=probs / probs.sum()))]
    else:
        style = cfg.sensor
    if cfg.twin_lidar not in TWIN_LIDAR_MOUNTS:
        raise ValueError(f"twin_lidar {cfg.twin_lidar!r}: expected 'stacked' or 'inverted'")
    inverted = style == "vlp32x2" and cfg.twin_lidar == "inverted"
    table = np.deg2rad(VLP32X2_INVERTED_ELEVATIONS_DEG if inverted else _TABLES[style])
    elevations = np.sort(table + rng.normal(0.0, np.deg2rad(cfg.elevation_jitter_deg), len(table)))
    lo, hi = cfg.azimuth_steps if cfg.azimuth_steps is not None else _AZIMUTH_STEPS[style]
    steps = int(rng.integers(lo, hi + 1)) * rng.uniform(*cfg.density_scale)
    if cfg.max_rays is not None:
        steps = min(steps, cfg.max_rays / len(table))
    steps = max(int(round(steps)), 16)
    return SensorSetup(
        style=style,
        mount_height=float(rng.uniform(*cfg.mount_height_m)),
        elevations=elevations,
        azimuth_steps=steps,
        azimuth_offset=float(rng.uniform(-np.pi, np.pi)),
        range_noise=float(rng.uniform(*cfg.range_noise_m)),
        dropout=float(rng.uniform(*cfg.dropout)),
        min_signal=float(cfg.min_return_signal / rng.uniform(*cfg.sensitivity)),
        intensity_scale=float(rng.uniform(*cfg.intensity_scale)),
        intensity_noise=float(cfg.intensity_noise),
    )
