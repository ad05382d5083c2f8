"""Synthetic LiDAR world: ray-cast spinning sensors over randomised road scenes with labelled objects."""

from fsd.sim.config import SimConfig
from fsd.sim.simulate import SimDataset, SimResult, points_in_boxes, simulate, simulate_frame

__all__ = ["SimConfig", "SimDataset", "SimResult", "points_in_boxes", "simulate", "simulate_frame"]
