"""PyBullet's CPU TinyRenderer seen through our pinhole cameras: RGB, metric depth, body ids, and points."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..cameras import OPENGL_TO_OPENCV, Camera

SKY = (255, 255, 255)  # TinyRenderer's clear colour where no body is hit
LIGHT = dict(lightDirection=[0.4, -0.3, 1.0], lightColor=[1.0, 1.0, 1.0], lightDistance=10.0, shadow=0,
             lightAmbientCoeff=0.55, lightDiffuseCoeff=0.5, lightSpecularCoeff=0.05)
NEAR, FAR = 0.01, 100.0  # metres; the far plane clips the 200 m ground at the horizon


def opengl_projection(cam: Camera, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """OpenGL projection ``[4, 4]`` equivalent to the pinhole ``cam`` (row 0 of the image at the top)."""
    w, h = cam.width, cam.height
    return np.array([
        [2 * cam.fx / w, 0.0, 1 - 2 * cam.cx / w, 0.0],
        [0.0, 2 * cam.fy / h, 2 * cam.cy / h - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def opengl_depth_to_metric(zbuf: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """Camera z-depth in metres from an OpenGL [0, 1] depth buffer."""
    return far * near / (far - (far - near) * zbuf)


def _tiny_render(p, client: int, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One TinyRenderer sample per pixel, at the pixel centres: RGB, z-depth (0 = nothing), body ids (-1 = none)."""
    view = OPENGL_TO_OPENCV @ cam.world_to_camera
    # TinyRenderer samples at integer window coordinates (pixel corners, y up); shifting the
    # principal point by half a pixel puts its samples on our pixel centres (u + 0.5, v + 0.5).
    sampled = replace(cam, cx=cam.cx - 0.5, cy=cam.cy + 0.5)
    _, _, rgba, zbuf, seg = p.getCameraImage(
        cam.width, cam.height, view.T.reshape(-1).tolist(), opengl_projection(sampled).T.reshape(-1).tolist(),
        renderer=p.ER_TINY_RENDERER, physicsClientId=client, **LIGHT)
    shape = (cam.height, cam.width)
    rgb = np.asarray(rgba, np.uint8).reshape(*shape, 4)[..., :3].copy()
    seg = np.asarray(seg, np.int64).reshape(shape)
    depth = opengl_depth_to_metric(np.asarray(zbuf, np.float64).reshape(shape)).astype(np.float32)
    depth[seg < 0] = 0.0
    return rgb, depth, seg


def supersampled(cam: Camera, factor: int) -> Camera:
    """``cam`` with ``factor`` times the pixels per axis over the same field of view: its pixel centres are
    the centres of a ``factor`` x ``factor`` grid of sub-pixels in each pixel of ``cam``."""
    return replace(cam, fx=cam.fx * factor, fy=cam.fy * factor, cx=cam.cx * factor, cy=cam.cy * factor,
                   width=cam.width * factor, height=cam.height * factor)


def box_filter(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean of each ``factor`` x ``factor`` block of an ``[H*f, W*f, C]`` uint8 image, rounded to uint8."""
    h, w = image.shape[0] // factor, image.shape[1] // factor
    blocks = image.reshape(h, factor, w, factor, -1).astype(np.float64)
    return np.rint(blocks.mean((1, 3))).astype(np.uint8)


def render_view(p, client: int, cam: Camera, supersample: int = 1, background: tuple[int, int, int] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB ``[H, W, 3]`` uint8, z-depth ``[H, W]`` float32 metres (0 = nothing), body ids ``[H, W]`` (-1 = none).

    The RGB is the mean of ``supersample`` x ``supersample`` samples in each pixel (a box filter over the
    pixel's square, as a camera's sensor integrates it): with one sample a pixel the silhouettes alias, and
    most of a restored object's error against such truth sat within 2 px of them (issue 21). Depth and body
    ids stay one sample at the pixel centre, from the same projection: a label or a depth is not averaged.
    Where no body is hit the samples take ``background`` (default the sky), before the filter, so an edge
    pixel blends the object with the background it is shown on.
    """
    rgb, depth, seg = _tiny_render(p, client, cam)
    if supersample > 1:
        rgb, _, seg_hi = _tiny_render(p, client, supersampled(cam, supersample))
    else:
        seg_hi = seg
    if background is not None:
        rgb[seg_hi < 0] = background
    return (box_filter(rgb, supersample) if supersample > 1 else rgb), depth, seg


def set_visible(p, client: int, bodies: list[int], poses: dict[int, tuple], visible: bool) -> None:
    """Show bodies at their poses, or hide them far below the far plane (TinyRenderer has no per-body toggle)."""
    for b in bodies:
        pos, quat = poses[b] if visible else ((0.0, 0.0, -10 * FAR), (0.0, 0.0, 0.0, 1.0))
        p.resetBasePositionAndOrientation(b, pos, quat, physicsClientId=client)


def points_from_depth(cams: list[Camera], images: list[np.ndarray], depths: list[np.ndarray], max_points: int,
                      centre: np.ndarray, radius: float, rng: np.random.Generator, far_fraction: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Coloured points ``[M, 3]``, ``[M, 3]`` uint8 back-projected from depth maps (no mesh is read).

    At most ``max_points`` are drawn at random, ``far_fraction`` of them among the pixels farther than
    ``radius`` from ``centre`` (the far ground) and the rest among the near ones.
    """
    pts, cols = [], []
    for cam, rgb, depth in zip(cams, images, depths):
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        xc = np.stack([(u + 0.5 - cam.cx) / cam.fx * z, (v + 0.5 - cam.cy) / cam.fy * z, z], -1)
        c2w = cam.camera_to_world
        world = xc @ c2w[:3, :3].T + c2w[:3, 3]
        pts.append(world)
        cols.append(rgb[v, u])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    near = np.linalg.norm(pts - centre, axis=1) < radius
    quota = {True: max_points - int(far_fraction * max_points), False: int(far_fraction * max_points)}
    picks = []
    for side, n in quota.items():
        idx = np.nonzero(near == side)[0]
        picks.append(idx if len(idx) <= n else rng.choice(idx, n, replace=False))
    pick = np.sort(np.concatenate(picks))
    return pts[pick].astype(np.float32), cols[pick]
