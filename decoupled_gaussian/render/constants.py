"""The 3DGS culling and compositing constants, shared by the Warp rasterizer and its float64 test twin."""

TILE_SIZE = 16
"""Edge of a screen tile in pixels: a Gaussian reaches every pixel of the tiles its 3-sigma square touches."""
LOW_PASS = 0.3
"""px² added to the 2D covariance diagonal (EWA anti-aliasing): every splat covers at least about a pixel."""
ALPHA_MAX = 0.99
"""Cap on a splat's α, so the transmittance in front of it can be recovered by division in the backward pass."""
ALPHA_MIN = 1.0 / 255.0
"""Splats fainter than one 8-bit step at a pixel are skipped there."""
T_MIN = 1e-4
"""Compositing stops before the splat that would take a pixel's transmittance below this."""
