"""Sanity check of a capture's camera layout before anything is trained on it.

Incremental SfM can fail without saying so: it registers a run of views at
one point, each turned a little further, as if the photographer had stood
still and panned (a pure-rotation, panorama-like solution). Every such view
still reprojects its own points well, so COLMAP reports a normal mean error,
but the layout is wrong and no Gaussian model can fit it: the shared bonsai
model had 43 of its 73 views at one point (held-out PSNR 13 dB).

The signature is a pair of views whose optical axes differ by a large angle
while their centres are much closer than their distance to what they look at.
A real orbit needs a baseline of about ``angle × depth`` to turn by ``angle``;
a hand-held capture never turns by 15° on the spot for many views in a row.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras import Camera, closest_point_to_axes


@dataclass
class PoseLayout:
    """What the check found: the views that turn on the spot, and the scale it judged them by."""

    stationary: list[str]
    """Names of views that have a partner turned by ≥ ``min_angle_deg`` within ``max_baseline`` × depth."""
    views: int
    depth: float
    """Median distance from the cameras to the scene (points in front of them, else the axes' focus point)."""
    min_angle_deg: float
    max_baseline: float

    @property
    def degenerate(self) -> bool:
        return len(self.stationary) >= max(3, int(np.ceil(0.1 * self.views)))

    def summary(self, source: str) -> str:
        more = len(self.stationary) - 4
        shown = ", ".join(self.stationary[:4]) + (f" and {more} more" if more > 0 else "")
        return (f"{source}: {len(self.stationary)} of {self.views} views ({shown}) are posed turning on the spot "
                f"(views more than {self.min_angle_deg:g}° apart within {self.max_baseline * self.depth:.3g} units "
                f"of each other, at a scene depth of {self.depth:.3g})")

    def message(self, source: str) -> str:
        return (f"{self.summary(source)}: the structure-from-motion model is degenerate, so nothing trained on it "
                f"can match the photos. Recompute the poses with `dgs sfm DATASET NEW_DATASET`, or pass "
                f"--accept-poses to train anyway")


def scene_depth(cameras: list[Camera], points: np.ndarray | None) -> float:
    """Median camera-to-scene distance: of the points in front of each camera, else of the axes' focus point."""
    depths = []
    if points is not None and len(points) >= 10:
        pts = points[:: max(1, len(points) // 5000)]
        for cam in cameras:
            _, z = cam.project(pts)
            if (z > 0).sum() >= 10:
                depths.append(float(np.median(z[z > 0])))
    if not depths:
        focus = closest_point_to_axes(cameras)
        depths = [float(np.linalg.norm(c.center - focus)) for c in cameras]
    return float(np.median(depths)) or 1.0


def check_pose_layout(cameras: list[Camera], points: np.ndarray | None = None, min_angle_deg: float = 15.0,
                      max_baseline: float = 0.05) -> PoseLayout:
    """Find views turned by ≥ ``min_angle_deg`` from another view within ``max_baseline`` × scene depth of it."""
    depth = scene_depth(cameras, points)
    if len(cameras) < 2:
        return PoseLayout([], len(cameras), depth, min_angle_deg, max_baseline)
    centres = np.stack([c.center for c in cameras])
    axes = np.stack([c.forward for c in cameras])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    close = np.linalg.norm(centres[:, None] - centres[None], axis=-1) < max_baseline * depth
    turned = axes @ axes.T < np.cos(np.radians(min_angle_deg))
    flagged = np.flatnonzero((close & turned).any(1))
    return PoseLayout([cameras[i].name for i in flagged], len(cameras), depth, min_angle_deg, max_baseline)
