"""The prepare stage: planar-based Gaussian training (paper §4.1.1, PGSR-style)."""
