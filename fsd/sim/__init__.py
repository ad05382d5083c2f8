"""Synthetic LiDAR world."""
