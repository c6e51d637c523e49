"""Readers and writers: 3DGS PLY, datasets (own format, COLMAP, transforms.json)."""
