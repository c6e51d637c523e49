"""The ground truth's anti-aliasing: a straight edge of a flat square, seen from above, renders with each edge pixel at
the fraction of its square that the square covers, computed here from the geometry alone; the masks stay the
one-sample projection at the pixel centres."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.synthetic.render import render_view

RES = 48
F = 60.0
HEIGHT = 1.0  # camera height over the square's top face, metres
HALF = 0.5  # the square's half side: it covers most of the frame; one edge crosses it
YAW = math.radians(17.0)  # the edge is neither a row nor a column of pixels
COLOUR = (0.2, 0.45, 0.8, 1.0)
FINE = 64  # analytic coverage: a 64 x 64 grid of points per pixel (error at most ~1/64 along one edge)


@pytest.fixture(scope="module")
def square():
    """A PyBullet world holding a thin flat square whose +x edge passes 0.07 m right of the camera's axis."""
    import pybullet as p

    client = p.connect(p.DIRECT)
    thickness = 1e-4
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[HALF, HALF, thickness], rgbaColor=list(COLOUR),
                              physicsClientId=client)
    centre = np.array([0.07 - HALF * math.cos(YAW), -HALF * math.sin(YAW), -thickness])
    quat = [0.0, 0.0, math.sin(YAW / 2), math.cos(YAW / 2)]
    body = p.createMultiBody(0.0, -1, vis, basePosition=centre.tolist(), baseOrientation=quat,
                             physicsClientId=client)
    # straight down from 1 m; "up" on the image is +y of the world
    cam = Camera("top", F, F, RES / 2, RES / 2, RES, RES,
                 look_at(np.array([0.0, 0.0, HEIGHT]), np.zeros(3), np.array([0.0, 1.0, 0.0])))
    yield p, client, body, cam, centre
    p.disconnect(client)


def in_square(cam: Camera, centre: np.ndarray, u: np.ndarray, v: np.ndarray, grow: float = 0.0) -> np.ndarray:
    """Whether the rays through image points ``(u, v)`` meet the square's top face, grown by ``grow`` metres."""
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)
    c2w = cam.camera_to_world
    dirs = rays @ c2w[:3, :3].T
    world = c2w[:3, 3] + (-c2w[2, 3] / dirs[..., 2])[..., None] * dirs  # on the plane z = 0
    local = world[..., :2] - centre[:2]
    c, s = math.cos(YAW), math.sin(YAW)
    x, y = local[..., 0] * c + local[..., 1] * s, -local[..., 0] * s + local[..., 1] * c
    return (np.abs(x) <= HALF + grow) & (np.abs(y) <= HALF + grow)


def analytic_coverage(cam: Camera, centre: np.ndarray) -> np.ndarray:
    """``[H, W]`` fraction of each pixel's square inside the square's top face (a FINE x FINE grid of points)."""
    s = (np.arange(FINE) + 0.5) / FINE
    u = (np.arange(cam.width)[:, None] + s[None]).reshape(-1)
    v = (np.arange(cam.height)[:, None] + s[None]).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    return in_square(cam, centre, uu, vv).reshape(cam.height, FINE, cam.width, FINE).mean((1, 3))


def coverage_from(rgb: np.ndarray, covered: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Per pixel, how far its colour lies from the background toward the square's (the fully covered pixels'
    mean), by least squares over the three channels."""
    full = rgb[covered].astype(np.float64).mean(0)
    d = full - background
    return ((rgb.astype(np.float64) - background) @ d) / (d @ d)


@pytest.mark.parametrize("background", [None, (0, 0, 0)])
def test_edge_pixels_take_the_covered_fraction_of_their_square(square, background):
    p, client, body, cam, centre = square
    truth = analytic_coverage(cam, centre)
    edge = (truth > 0.02) & (truth < 0.98)
    assert 40 <= edge.sum() <= 120, edge.sum()  # one edge across 48 rows, 1-2 pixels a row
    bg = np.array(background if background is not None else (255, 255, 255), np.float64)
    rgb, depth, seg = render_view(p, client, cam, supersample=4, background=background)
    full = truth == 1.0
    assert rgb[full].std(0).max() < 1.5  # the face is evenly lit: its colour is one reference
    measured = coverage_from(rgb, full, bg)
    err = np.abs(measured - truth)
    # A 4 x 4 grid of samples estimates a straight edge's area within 1/8 of the pixel (the worst case, an
    # axis-aligned edge just past a row of samples, misses half a row of 4); the analytic grid adds 1/64,
    # uint8 1/255 of the contrast. This edge is tilted: each column of 4 samples errs by up to 1/8 of its
    # quarter of the pixel, and the four columns' errors (uniform in +-1/32) partly cancel, mean |sum| 0.029.
    # Measured: max 0.05, mean 0.020; 2 x 2 samples give a mean of 0.072, one sample 0.236.
    assert err[edge].max() <= 1 / 8 + 1 / 64 + 0.01, err[edge].max()
    assert err[edge].mean() < 0.04, err[edge].mean()
    assert err[~edge].max() < 0.03  # within 0.02 of wholly in or out: the square's colour or the background's
    # Over the edge, the coverage adds up to the analytic area to a few hundredths of a pixel a pixel.
    assert abs(measured[edge].sum() - truth[edge].sum()) < 0.02 * edge.sum()
    # One sample a pixel has no fractions: an edge pixel is the square's colour or the background's.
    aliased, _, seg1 = render_view(p, client, cam, supersample=1, background=background)
    one = coverage_from(aliased, full, bg)
    assert np.minimum(np.abs(one[edge]), np.abs(one[edge] - 1)).max() < 0.02
    assert np.abs(one - truth)[edge].mean() > 0.15
    # The mask is the one-sample projection: the same as without supersampling, and the pixel centre's side
    # of the edge wherever the centre is more than 1 mm (0.06 px) from it.
    np.testing.assert_array_equal(seg, seg1)
    u, v = np.meshgrid(np.arange(RES) + 0.5, np.arange(RES) + 0.5)
    inner, outer = in_square(cam, centre, u, v, -1e-3), in_square(cam, centre, u, v, 1e-3)
    assert (seg[inner] == body).all() and (seg[~outer] == -1).all()
    assert (outer & ~inner).sum() < 0.2 * edge.sum()
    assert ((depth > 0) == (seg >= 0)).all()
