"""Camera rigs: rings of training views, off-ring novel views, and the orbit radius that frames the objects."""
from __future__ import annotations

import math

import numpy as np

from ..cameras import Camera, look_at
from .config import SceneConfig


def ring_cameras(target: np.ndarray, distance: float, elevations_deg: np.ndarray, azimuths_deg: np.ndarray,
                 resolution: int, fov_deg: float) -> list[Camera]:
    """Pinhole cameras at the given elevations/azimuths around ``target``, looking at it."""
    f = 0.5 * resolution / math.tan(math.radians(fov_deg) / 2)
    cams = []
    for i, (el, az) in enumerate(zip(np.radians(elevations_deg), np.radians(azimuths_deg))):
        eye = target + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(Camera(f"{i:04d}", f, f, resolution / 2, resolution / 2, resolution, resolution,
                           look_at(eye, target, np.array([0.0, 0.0, 1.0]))))
    return cams


def training_poses(views: int) -> tuple[np.ndarray, np.ndarray]:
    """Elevations and azimuths (degrees) of the training views: 1-3 rings between 20 and 55 degrees."""
    rings = 1 if views < 12 else 2 if views < 24 else 3
    elevations = np.linspace(20.0, 55.0, rings) if rings > 1 else np.array([35.0])
    counts = [views // rings + (r < views % rings) for r in range(rings)]
    el = np.concatenate([np.full(n, e) for e, n in zip(elevations, counts)])
    az = np.concatenate([(np.arange(n) + r / rings) * 360.0 / n for r, n in enumerate(counts)])
    return el, az


def novel_poses(views: int, training_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Object ground-truth poses: a spiral from -30 to 75 degrees elevation, golden-angle azimuths.

    They lie off the training rings (the elevations never repeat a ring's), and
    the low ones look at the object's underside, which no training view sees.
    """
    i = np.arange(views)
    el = -30.0 + 105.0 * (i + 0.5) / max(views, 1)
    az = 180.0 / max(training_views, 1) + i * 137.50776405
    return el, az % 360.0


def framing_distance(vertices: np.ndarray, target: np.ndarray, config: SceneConfig) -> float:
    """Orbit radius at which the objects' 2D bounding box spans ``config.fill`` of the frame.

    Starts from the bounding sphere (which overestimates) and rescales twice by
    the mean measured span over the training cameras; the span is nearly
    inversely proportional to the distance, so this converges quickly.
    """
    radius = float(np.linalg.norm(vertices - target, axis=1).max())
    distance = radius / math.sin(math.atan(config.fill * math.tan(math.radians(config.fov_deg) / 2)))
    for _ in range(3):
        cams = ring_cameras(target, distance, *training_poses(config.views), config.resolution, config.fov_deg)
        spans = [np.ptp(c.project(vertices)[0], axis=0).max() / config.resolution for c in cams]
        distance *= float(np.mean(spans)) / config.fill
        distance = max(distance, 1.5 * radius)  # never inside the objects
    return distance
