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
        self,
        num_frames: int,
        sim_cfg=None,
        augment: bool = True,
        db_frames: int = 200,
        tilt_std: float = 0.0,
        trans_xy: float = 0.0,
    ) -> None:
        from fsd.data.augment import AugmentConfig, GTDatabase
        from fsd.sim import SimConfig, SimDataset

        self.dataset = SimDataset("train", num_frames, sim_cfg or SimConfig.training())
        self.cache: dict[int, Frame] = {}
        self.augment_cfg = (
            AugmentConfig(tilt_std=tilt_std, trans_std=(trans_xy, trans_xy, 0.2)) if augment else None
        )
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


class AlternatingSimSource:
    """frame_source(index, rng) over several simulated worlds in turn: pool index i from world i mod n.

    `fsd train --sim mixed` uses it to keep the capped training world (sparse sensors, the simulated test split's
    world) beside the native-resolution one, half and half, with different scenes in each (index i of one world is
    never drawn beside index i of another); `--sim training,training,native` gives each of three worlds a third.
    Every source keeps its own ground-truth database.
    """

    def __init__(self, *worlds: SimTrainSource) -> None:
        if len(worlds) < 2:
            raise ValueError(f"AlternatingSimSource needs at least two worlds, got {len(worlds)}")
        self.worlds = worlds
        self.augment_cfg = worlds[0].augment_cfg

    def __call__(self, index: int, rng: np.random.Generator) -> Frame:
        return self.worlds[index % len(self.worlds)](index, rng)


class MixedTrainSource:
    """frame_source(index, rng) drawing a real labelled frame with probability real_share, else `sim`'s frame.

    Real frames (any ``load_split`` spec, e.g. ``av1-train:DIR``) get the same flips, rotation, scaling,
    translation and tilt as simulated ones, and ground-truth sampling from a database of their own objects
    (real pedestrians pasted into real scans). Their unknown-class boxes (label -1) stay background.
    """

    def __init__(self, sim, real_frames: list[Frame], real_share: float, augment: bool = True) -> None:
        from fsd.data.augment import GTDatabase

        if not real_frames:
            raise ValueError("MixedTrainSource needs at least one real frame")
        if not 0.0 < real_share <= 1.0:
            raise ValueError(f"real_share must be in (0, 1], got {real_share}")
        self.sim = sim
        self.real = real_frames
        self.real_share = real_share
        self.augment_cfg = sim.augment_cfg if augment else None
        self.db = GTDatabase.build(real_frames) if augment else None

    def __call__(self, index: int, rng: np.random.Generator) -> Frame:
        from fsd.data.augment import augment

        if rng.random() >= self.real_share:
            return self.sim(index, rng)
        frame = self.real[int(rng.integers(len(self.real)))]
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
