"""Readers of real LiDAR formats and augmentation."""

from fsd.data.readers import FORMATS, infer_format, load_split, read_frame

__all__ = ["FORMATS", "infer_format", "load_split", "read_frame"]
