"""FSD: Fully Sparse 3D Object Detection (Fan et al., NeurIPS 2022) in pure, device-agnostic PyTorch."""

from fsd.structures import CLASS_NAMES, Detections, Frame

__version__ = "0.1.0"  # the one place the version is written (pyproject.toml reads it)

__all__ = ["CLASS_NAMES", "Detections", "Frame", "__version__", "load_detector"]


def load_detector(path_or_preset: str = "cpu", device: str = "cpu"):
    """A ready, eval-mode detector: a checkpoint path, or a preset name (its shipped weights if any)."""
    from fsd.detector import load_detector as _load

    return _load(path_or_preset, device)
