"""Readers of real LiDAR formats and augmentation."""
