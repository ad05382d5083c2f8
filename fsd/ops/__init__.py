"""Pure, device-agnostic ops of FSD (voxelization, pooling, CCL, boxes, windows)."""
