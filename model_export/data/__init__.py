"""Synthetic posed multi-view data with exact depth, rendered in torch (CPU or CUDA)."""
