"""Helpers of the model tests: a small simulated world, permissive configs, batching."""

from __future__ import annotations

from dataclasses import replace

import torch

from fsd.config import PRESETS, FSDConfig
from fsd.sim import SimConfig, simulate_frame
from fsd.structures import Frame
from fsd.train import frames_to_batch

SMALL_SIM = replace(
    SimConfig.training(),
    scene_range_m=30.0,
    max_range_m=40.0,
    num_cars=(3, 4),
    num_trucks=(1, 1),
    num_buses=(0, 0),
    num_pedestrians=(2, 2),
    num_cyclists=(1, 1),
    num_trailers=(0, 0),
    max_rays=20_000,
)


def make_small_frames() -> list[Frame]:
    """Four small simulated frames (seeded)."""
    return [simulate_frame(seed, SMALL_SIM) for seed in (11, 12, 13, 14)]


def permissive(cfg: FSDConfig) -> FSDConfig:
    """A config whose untrained model still produces groups and detections (low thresholds)."""
    k = cfg.num_classes
    return replace(
        cfg,
        grouping=replace(cfg.grouping, score_thresh=(0.0,) * k, max_fg_per_class=300, max_groups=40),
        test=replace(cfg.test, score_thresh=0.0),
    )


def batch_of(frames: list[Frame], cfg: FSDConfig, step: int = 0):
    torch.manual_seed(0)
    return frames_to_batch(frames, cfg, "cpu", step, min_points=5)


TINY = PRESETS["tiny"]
