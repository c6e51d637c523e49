"""Rendering a simulation: the orbiting camera of the config, frames over the restored scene, MP4 and PLYs.

The camera follows PhysGaussian's config keys (``init_azimuthm``,
``init_elevation``, ``init_radius``, ``move_camera``, ``delta_a/e/r``): it
orbits a target point about the world's up direction, azimuth 0 being the
side of the reference camera (``default_camera_index``) when one exists.
With the config's ``follow`` (ours) each frame's orbit camera pans and tilts
about its own centre to keep the object where frame 0 shows it
(:class:`FrameCameras`): a capture is reconstructed only near its photos, so a
camera far enough to see a whole fall shows a small patch of scene in a black
void, a fixed near one loses the object within frames, and one that travels
with the object leaves the photographed viewpoints.
Frames are written with imageio-ffmpeg to a temp file renamed on success, so
an interrupted run never leaves a truncated MP4.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.gaussians import GaussianCloud
from decoupled_gaussian.io.atomic import atomic_path
from decoupled_gaussian.render.helpers import render_sh
from decoupled_gaussian.simulate.config import CameraConfig

MAX_ELEVATION = 89.0
"""Elevations are clamped here: straight above the target the orbit has no defined 'up' on screen."""


@dataclass(frozen=True)
class RenderOptions:
    """How frames are rendered; None sizes come from the reference camera (or 320×240 without one)."""

    width: int | None = None
    height: int | None = None
    fov_deg: float = 50.0
    """Horizontal field of view when there is no reference camera."""
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ply_every: int = 0
    """Write frames/frame_NNNN.ply every K frames (0 = none)."""
    contact_frames: int = 8
    """Frames on the contact sheet."""

    def validate(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and 8 <= v <= 8192):
                raise UserError(f"--{name} = {v!r} must be an integer in [8, 8192]")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise UserError(f"--fov = {self.fov_deg} must be in [1, 170] degrees")
        if self.ply_every < 0:
            raise UserError(f"--ply-every = {self.ply_every} must be >= 0")
        if len(self.background) != 3 or not all(0.0 <= c <= 1.0 for c in self.background):
            raise UserError(f"--background = {self.background} must be three numbers in [0, 1]")


def horizontal_axis(up: np.ndarray, toward: np.ndarray | None = None) -> np.ndarray:
    """A unit vector ⟂ up: `toward` projected onto the horizontal plane, else the world axis least along up."""
    up = up / np.linalg.norm(up)
    least_up_axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    for v in ([] if toward is None else [np.asarray(toward, dtype=np.float64)]) + [least_up_axis]:
        h = v - (v @ up) * up
        if np.linalg.norm(h) > 1e-6 * max(np.linalg.norm(v), 1e-12):
            return h / np.linalg.norm(h)
    raise AssertionError("unreachable: some world axis is not parallel to up")


def orbit_cameras(cam: CameraConfig, n_frames: int, target: np.ndarray, up: np.ndarray, radius: float,
                  reference: Camera | None, options: RenderOptions) -> list[Camera]:
    """One camera per frame (frame 0 = the initial state).

    With a reference camera and neither ``move_camera`` nor ``init_radius``
    set, every frame uses the reference pose itself (PhysGaussian renders the
    dataset camera then). Otherwise the camera sits at azimuth a, elevation e
    (degrees) and distance r from ``target``; ``radius`` is r when
    ``init_radius`` is 0. Intrinsics come from the reference camera (scaled to
    the render size) or from ``options.fov_deg``.
    """
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    target = np.asarray(target, dtype=np.float64)
    w, h, fx, fy, cx, cy = _intrinsics(reference, options)
    if reference is not None and not cam.move_camera and cam.init_radius == 0:
        w2c = reference.world_to_camera
        return [Camera(f"frame_{f:04d}", fx, fy, cx, cy, w, h, w2c) for f in range(n_frames)]
    e1 = horizontal_axis(up, None if reference is None else reference.center - target)
    e2 = np.cross(up, e1)
    out = []
    for f in range(n_frames):
        k = f if cam.move_camera else 0
        a = math.radians(cam.init_azimuthm + k * cam.delta_a)
        e = math.radians(max(-MAX_ELEVATION, min(MAX_ELEVATION, cam.init_elevation + k * cam.delta_e)))
        start = cam.init_radius if cam.init_radius > 0 else radius
        r = start + k * cam.delta_r
        if not r > 0:  # only delta_r shrinks a positive start: the callers give a radius > 0
            given = f"init_radius = {start:g}" if cam.init_radius > 0 else f"the derived distance {start:.3g}"
            raise UserError(f"camera radius {r:.3g} at frame {f} ({given} + {k} x delta_r = {cam.delta_r:g}) must be "
                            "> 0; shrink |delta_r| or frame_num")
        eye = target + r * (math.cos(e) * (math.cos(a) * e1 + math.sin(a) * e2) + math.sin(e) * up)
        out.append(Camera(f"frame_{f:04d}", fx, fy, cx, cy, w, h, look_at(eye, target, up)))
    return out


FOLLOW_TIME_S = 0.05
"""Time constant of the follow (seconds): the camera's target settles within a few of these after the object's
velocity changes. In free fall it trails the centre of mass by g·τ² (2.5 cm at 9.8 m/s²). On the fox's knock-off
(docs/decisions.md, the follow camera; 270 × 480 px frames) 0.05 s kept the projected centre of mass within 46 px
of its start, 0.08 s within 69 px, 0.03 s within 31 px but with 0.85 of the landing's jolt passed on."""


class FollowTarget:
    """A critically damped follow of the centre of mass, one frame at a time (causal: frame f sees frames ≤ f).

    The target p tracks the centre of mass c with the object's own velocity fed forward: the error e = p − c obeys
    e'' = −ω²e − 2ωe' − c'' (ω = 1/τ), so an object at constant velocity is followed without lag, an accelerating one
    with a lag of |c''|/ω², and a sudden change of the object's velocity (the kick, a landing) reaches the camera
    spread over a few τ and without oscillation (critical damping). Between frames c is taken to move at the constant
    velocity its two frames imply, and e is advanced by the exact solution of the homogeneous equation, so the
    result does not depend on how the frame time is split. Frame 0 starts at rest on the centre of mass.
    """

    def __init__(self, start: np.ndarray, frame_dt: float, time_s: float = FOLLOW_TIME_S):
        if not (frame_dt > 0 and time_s > 0):
            raise ValueError(f"frame_dt = {frame_dt} and time_s = {time_s} must be > 0")
        self.omega, self.dt = 1.0 / time_s, frame_dt
        self.com = np.asarray(start, dtype=np.float64).copy()
        self.velocity = np.zeros(3)  # the object's, over the last frame
        self.error = np.zeros(3)  # e = p − c
        self.error_rate = np.zeros(3)  # e'

    def step(self, com: np.ndarray) -> np.ndarray:
        """The target [3] for the next frame's centre of mass `com` [3]."""
        com = np.asarray(com, dtype=np.float64)
        velocity = (com - self.com) / self.dt
        e, de = self.error, self.error_rate - (velocity - self.velocity)  # c' jumped; p' did not
        b, decay = de + self.omega * e, math.exp(-self.omega * self.dt)  # e(t) = (e + b t) exp(−ωt)
        self.error, self.error_rate = (e + b * self.dt) * decay, (de - self.omega * b * self.dt) * decay
        self.com, self.velocity = com, velocity
        return com + self.error


def follow_targets(com: np.ndarray, frame_dt: float, time_s: float = FOLLOW_TIME_S) -> np.ndarray:
    """[F, 3] follow targets of a centre-of-mass track `com` [F, 3] (:class:`FollowTarget`; row 0 = com[0])."""
    com = np.asarray(com, dtype=np.float64)
    follow = FollowTarget(com[0], frame_dt, time_s)
    return np.stack([com[0]] + [follow.step(c) for c in com[1:]])


PAN_MIN_COS = 1e-6
"""A pan/tilt pose must keep its optical axis at least this cosine away from the vertical (about 0.2 millidegrees):
closer, the camera's heading is undefined and a level 'right' axis cannot be formed."""


def heading_pitch(forward: np.ndarray, up: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> tuple[float, float]:
    """The azimuth (about `up`, from `e1` toward `e2`) and elevation (radians) of a world direction."""
    f = np.asarray(forward, dtype=np.float64)
    return math.atan2(f @ e2, f @ e1), math.atan2(f @ up, math.hypot(f @ e1, f @ e2))


def level_rotation(heading: float, pitch: float, up: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> np.ndarray:
    """World-to-camera rotation [3, 3] (OpenCV rows: right, down, forward) of a level camera looking along heading
    and pitch: :func:`~decoupled_gaussian.cameras.look_at`'s, so an orbit camera has no roll against it."""
    h = math.cos(heading) * e1 + math.sin(heading) * e2
    return look_at(np.zeros(3), math.cos(pitch) * h + math.sin(pitch) * up, up)[:3, :3]


def _oriented(camera: Camera, rotation: np.ndarray) -> Camera:
    """The camera turned about its own centre to the world-to-camera `rotation` [3, 3]."""
    w2c = np.eye(4)
    w2c[:3, :3] = rotation
    w2c[:3, 3] = -rotation @ camera.center
    return dataclasses.replace(camera, world_to_camera=w2c)


class PanTilt:
    """Turning a camera about its own centre, as on a tripod, so that a target is seen where a start point was.

    The camera's orientation is split into a level pose (heading about ``up`` and pitch, right axis horizontal) and
    a fixed roll about its optical axis (zero for the orbit's :func:`look_at` cameras; a reference camera's own).
    The pan changes the heading, the tilt the pitch, so the roll and a level horizon are kept. Given the start
    point's ray in the level camera's axes (a, b, c), the pitch θ that gives the target ray its elevation z solves
    c·sinθ − b·cosθ = z, and the heading then turns the ray's horizontal part onto the target's: the rotation maps
    the target ray onto the start ray exactly (a camera-fixed ray, so the same pixel). Of the two pitches the one
    that keeps the ray in front of the camera's heading is taken, and it must stay short of the vertical.
    """

    def __init__(self, up: np.ndarray):
        self.up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        self.e1 = horizontal_axis(self.up)
        self.e2 = np.cross(self.up, self.e1)

    def angles(self, camera: Camera, start: np.ndarray, target: np.ndarray) -> tuple[float, float] | None:
        """(pan, tilt) in radians that bring `target` [3] to the pixel where `camera` sees `start` [3]; None where
        no level pose does: the start or the target at the camera centre, the start not in front of the camera,
        the target (nearly) straight above or below the camera, or a pose that would have to look past the
        vertical, or the camera itself looking (nearly) straight up or down."""
        centre = camera.center
        s, t = np.asarray(start, dtype=np.float64) - centre, np.asarray(target, dtype=np.float64) - centre
        scale = max(1.0, float(np.abs(centre).max()))
        if np.linalg.norm(s) <= 1e-12 * scale or np.linalg.norm(t) <= 1e-12 * scale:
            return None
        heading0, pitch0 = heading_pitch(camera.world_to_camera[2, :3], self.up, self.e1, self.e2)
        if math.cos(pitch0) < PAN_MIN_COS:
            return None
        a, b, c = level_rotation(heading0, pitch0, self.up, self.e1, self.e2) @ (s / np.linalg.norm(s))
        t /= np.linalg.norm(t)
        z, horizontal, rho = float(t @ self.up), math.hypot(t @ self.e1, t @ self.e2), math.hypot(b, c)
        if c <= 0 or horizontal < PAN_MIN_COS or abs(z) >= rho:
            return None
        pitch = math.atan2(b, c) + math.asin(z / rho)
        if math.cos(pitch) < PAN_MIN_COS:
            return None
        heading = math.atan2(t @ self.e2, t @ self.e1) + math.atan2(a, b * math.sin(pitch) + c * math.cos(pitch))
        pan = math.remainder(heading - heading0, 2 * math.pi)
        return pan, pitch - pitch0

    def turned(self, camera: Camera, pan: float, tilt: float) -> Camera:
        """`camera` panned by `pan` about ``up`` and tilted by `tilt` (radians, the pitch clamped short of the
        vertical), its roll about the optical axis kept; unchanged when it looks straight up or down."""
        heading0, pitch0 = heading_pitch(camera.world_to_camera[2, :3], self.up, self.e1, self.e2)
        if math.cos(pitch0) < PAN_MIN_COS:
            return camera
        limit = math.acos(PAN_MIN_COS)
        pitch = min(limit, max(-limit, pitch0 + tilt))
        level0 = level_rotation(heading0, pitch0, self.up, self.e1, self.e2)
        roll = camera.world_to_camera[:3, :3] @ level0.T  # a rotation about the optical axis
        return _oriented(camera, roll @ level_rotation(heading0 + pan, pitch, self.up, self.e1, self.e2))


class FrameCameras:
    """The camera of each frame, asked for in frame order while the simulation runs (the simulate stage's
    ``FrameRecorder``): the orbit's camera (:func:`orbit_cameras`), or with ``follow`` that camera panned and tilted
    about its own centre (:class:`PanTilt`) so that the follow target (:class:`FollowTarget`) is seen at the pixel
    where the orbit camera sees the frame-0 centre of mass. The camera stays where the orbit puts it, near the
    photographed viewpoints: a capture's Gaussians look right only from there (a camera moved along with the
    object went below the bonsai's table and in front of the fox's unphotographed room). Frame 0 is the orbit
    camera itself. Where no level pan/tilt reaches the target (:meth:`PanTilt.angles`), the previous frame's pan and
    tilt are kept (those frames are recorded as held)."""

    def __init__(self, orbit: list[Camera], follow: bool, frame_dt: float, up: np.ndarray,
                 time_s: float = FOLLOW_TIME_S):
        self.orbit, self.follow, self.frame_dt, self.time_s = orbit, follow, frame_dt, time_s
        self.pan_tilt = PanTilt(up)
        self.pans: list[float] = []
        """Per frame so far: the pan about ``up`` from the orbit camera (radians; zeros without follow)."""
        self.tilts: list[float] = []
        """Per frame so far: the change of pitch from the orbit camera (radians; zeros without follow)."""
        self.held: list[int] = []
        """The frames that kept the previous frame's pan and tilt (no level pose reached the target)."""
        self._target: FollowTarget | None = None
        self._start: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.orbit)

    def camera(self, index: int, com: np.ndarray) -> Camera:
        """Frame `index`'s camera, given that frame's centre of mass `com` [3] (world units)."""
        if index != len(self.pans):
            raise ValueError(f"frame {index} asked for after {len(self.pans)} frames: cameras go in frame order")
        if not self.follow or self._target is None:
            if self.follow:
                com = np.asarray(com, dtype=np.float64)
                self._target, self._start = FollowTarget(com, self.frame_dt, self.time_s), com.copy()
            self.pans.append(0.0)
            self.tilts.append(0.0)
            return self.orbit[index]
        angles = self.pan_tilt.angles(self.orbit[index], self._start, self._target.step(com))
        if angles is None:
            self.held.append(index)
            angles = self.pans[-1], self.tilts[-1]
        self.pans.append(angles[0])
        self.tilts.append(angles[1])
        return self.pan_tilt.turned(self.orbit[index], *angles)

    def record(self) -> dict:
        """The mode for simulation.json: orbit, or follow with its time constant, the per-frame pan and tilt from
        the orbit camera (degrees) and the frames that held the previous frame's."""
        if not self.follow:
            return {"mode": "orbit"}
        return {"mode": "follow", "follow_time_s": self.time_s,
                "pan_deg": [math.degrees(a) for a in self.pans], "tilt_deg": [math.degrees(a) for a in self.tilts],
                "held_frames": list(self.held)}


def _intrinsics(reference: Camera | None, options: RenderOptions) -> tuple[int, int, float, float, float, float]:
    if reference is None:
        w, h = options.width or 320, options.height or 240
        fx = 0.5 * w / math.tan(math.radians(options.fov_deg) / 2)
        return w, h, fx, fx, w / 2, h / 2
    w = options.width or int(reference.width)
    s = w / reference.width
    h = options.height or int(round(reference.height * s))
    sy = h / reference.height
    return w, h, reference.fx * s, reference.fy * sy, reference.cx * s, reference.cy * sy


def render_frame(cloud: GaussianCloud, camera: Camera, background: tuple[float, float, float]) -> np.ndarray:
    """uint8 [H, W, 3] image of the cloud (object and scene in one pass, so occlusion is exact)."""
    bg = torch.tensor(background, dtype=torch.float32, device=cloud.device)
    with torch.no_grad():
        img, _, _ = render_sh(cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, camera, background=bg)
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


class VideoWriter:
    """MP4 (H.264, yuv420p) through imageio-ffmpeg, written to a temp name and renamed on close."""

    def __init__(self, path: Path, fps: float):
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the backend; fail here with its name, not inside imageio)
        except ImportError as e:
            raise UserError(f"writing the MP4 needs imageio and imageio-ffmpeg ({e}); "
                            "pip install imageio-ffmpeg") from None
        self._imageio, self.path, self.fps = imageio, Path(path), fps
        self.frames = 0

    def __enter__(self) -> "VideoWriter":
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._writer = self._imageio.get_writer(tmp, format="FFMPEG", fps=self.fps, codec="libx264", quality=8,
                                                pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
        return self

    def append(self, frame: np.ndarray) -> None:
        """Add an [H, W, 3] uint8 frame; odd sizes are padded by one edge row/column (yuv420p needs even)."""
        h, w = frame.shape[:2]
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        self._writer.append_data(frame)
        self.frames += 1

    def __exit__(self, *exc) -> None:
        self._writer.close()
        self._atomic.__exit__(*exc)


def sheet_indices(n_frames: int, count: int) -> list[int]:
    """`count` frame indices spread evenly over [0, n_frames), first and last included."""
    return sorted(set(np.linspace(0, n_frames - 1, min(count, n_frames)).round().astype(int).tolist()))
