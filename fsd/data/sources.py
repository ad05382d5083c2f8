"""Training and evaluation frame sources: simulated splits (cached) and real folders."""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import numpy as np

from fsd.structures import Frame


class SimTrainSource:
    """frame_source(index, rng) for the trainer: simulated train frames, cached, then augmented.

    The ground-truth database for copy-paste sampling is built from the first `db_frames` frames; tilt_std (rad)
    turns on the roll/pitch augmentation (fsd.data.augment.tilt).
    """

    def __init__(
        self, num_frames: int, sim_cfg=None, augment: bool = True, db_frames: int = 200, tilt_std: float = 0.0
    ) -> None:
        from fsd.data.augment import AugmentConfig, GTDatabase
        from fsd.sim import SimConfig, SimDataset

        self.dataset = SimDataset("train", num_frames, sim_cfg or SimConfig.training())
        self.cache: dict[int, Frame] = {}
        self.augment_cfg = AugmentConfig(tilt_std=tilt_std) if augment else None
        self.db = None
        if augment:
            self.db = GTDatabase.build(self.frame(i) for i in range(min(db_frames, num_frames)))

    def frame(self, index: int) -> Frame:
        if index not in self.cache:
            self.cache[index] = self.dataset[index]
        return self.cache[index]

    def __call__(self, index: int, rng: np.random.Generator) -> Frame:
        from fsd.data.augment import augment

        frame = self.frame(index)
        if self.augment_cfg is None:
            return frame
        return augment(frame, rng, self.augment_cfg, self.db)


def eval_frames(spec: str, num_frames: int | None = None, sim_cfg=None) -> list[Frame]:
    """Frames of an evaluation spec: `sim:test` / `sim:val` (num_frames, default 100), `kitti:DIR`, `av2:DIR`."""
    kind, _, rest = spec.partition(":")
    if kind == "sim":
        from fsd.sim import SimConfig, SimDataset
        from fsd.sim.simulate import Split

        split = cast(Split, rest or "test")  # SimDataset refuses any other name
        ds = SimDataset(split, num_frames or 100, sim_cfg or SimConfig.training())
        return [ds[i] for i in range(len(ds))]
    from fsd.data.readers import load_split

    frames = load_split(spec)
    return frames[:num_frames] if num_frames else frames


FrameSource = Callable[[int, np.random.Generator], Frame]
