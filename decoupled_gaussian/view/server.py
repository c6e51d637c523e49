"""The viser page of ``dgs view``: a thin layer of widgets over :class:`ViewerController`.

Every callback goes through :meth:`ViewerPage._guard`, so a stage's
UserError (or a bug) becomes a readable line on the page and the server
keeps serving.
"""
from __future__ import annotations

import collections
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from .. import log
from ..errors import UserError
from ..gaussians import GaussianCloud
from .controller import MATERIALS, VIEWS, ViewerController, splats


def import_viser():
    """viser is an optional extra: a missing install is a one-line user error naming it."""
    try:
        import viser
    except ImportError:
        raise UserError("dgs view needs the viser package: pip install 'decoupled-gaussian[view]'") from None
    return viser


def _wxyz(R: np.ndarray) -> np.ndarray:
    import viser.transforms as tf

    return tf.SO3.from_matrix(R).wxyz


class ViewerPage:
    """One viser server showing one workspace."""

    def __init__(self, controller: ViewerController, host: str = "127.0.0.1", port: int = 8080):
        viser = import_viser()
        self.c = controller
        self.server = viser.ViserServer(host=host, port=port, label="DecoupledGaussian", verbose=False)
        self.frames: list = []
        self.node_rays: collections.deque = collections.deque(maxlen=8)  # rays of recent frustum clicks
        self._build_scene()
        self._build_gui()
        self._show_view()
        threading.Thread(target=self._poll_jobs, name="dgs-view-poll", daemon=True).start()

    # ---- helpers
    def _guard(self, action):
        """Wrap a callback: errors go to the page's message line, never up into viser."""

        def run(*args):
            try:
                action(*args)
            except UserError as e:
                self._message(f"**error:** {e}")
            except Exception as e:  # a bug: the traceback goes to the log, the page gets one line
                log.warn(traceback.format_exc())
                self._message(f"**internal error:** {type(e).__name__}: {e}")

        return run

    def _message(self, text: str) -> None:
        self.msg.content = text

    def _selection_text(self) -> str:
        sel = self.c.selection
        if sel is None:
            return "selection: none (click the object)"
        return (f"selection: **{int(sel.mask.sum())}** of {len(self.c.features_cloud)} Gaussians "
                f"(τ = {self.c.segment_config.tau:.2f}, {sel.outliers} outliers removed)")

    def _put_splats(self, cloud, tint=None) -> None:
        s = splats(cloud, tint)
        self.server.scene.add_gaussian_splats("/gaussians", centers=s.centers, covariances=s.covariances,
                                              rgbs=s.rgbs, opacities=s.opacities)

    # ---- scene
    def _build_scene(self) -> None:
        scene, c = self.server.scene, self.c
        up = c.up
        scene.set_up_direction(tuple(float(v) for v in up))
        centres = np.stack([cam.center for cam in c.cameras])
        size = float(np.linalg.norm(centres.max(0) - centres.min(0))) or 1.0
        for i, cam in enumerate(c.cameras):
            c2w = cam.camera_to_world
            fov = 2 * np.arctan(cam.height / (2 * cam.fy))
            frustum = scene.add_camera_frustum(f"/cameras/{i:03d}", fov=float(fov), aspect=cam.width / cam.height,
                                               scale=0.03 * size, thickness=1.5, thickness_units="screen",
                                               color=(60, 90, 200),
                                               wxyz=_wxyz(c2w[:3, :3]), position=c2w[:3, 3])
            frustum.on_click(self._guard(lambda event, i=i: self._frustum_clicked(event, i)))
        self._set_initial_camera(0)
        scene.on_click()(self._guard(self._on_click))
        # impulse arrow: anchor at the object, tip on a translate-only gizmo
        self.arrow_scale = 0.1 * size
        self.anchor = c.object_centre()
        self.tip = scene.add_transform_controls("/impulse/tip", scale=0.5 * self.arrow_scale, disable_rotations=True,
                                                depth_test=False, visible=False)
        self.tip.on_update(self._guard(lambda _: self._arrow_moved()))
        self.arrow = None
        self._place_arrow(reset=True)

    def _set_initial_camera(self, i: int) -> None:
        pose, init = self.c.initial_view(i), self.server.initial_camera
        init.position, init.look_at, init.up, init.fov = pose["position"], pose["look_at"], pose["up"], pose["fov"]

    def _frustum_clicked(self, event, i: int) -> None:
        self.node_rays.append(tuple(event.ray_direction))  # first: the scene click of the same ray checks it
        self._snap(event.client, i)

    def _snap(self, client, i: int) -> None:
        pose = self.c.camera_view(i)
        with client.atomic():
            client.camera.fov = pose["fov"]
            client.camera.position = pose["position"]
            client.camera.look_at = pose["look_at"]
            client.camera.up_direction = pose["up"]
        self._message(f"view snapped to training camera {i} ({self.c.cameras[i].name})")

    def _place_arrow(self, reset: bool = False) -> None:
        """Draw the arrow from the object's centre to the gizmo; ``reset`` puts the tip at the initial length."""
        if self.anchor is None:
            return
        imp = self.c.impulse
        if reset:
            d = np.asarray(imp.direction, dtype=np.float64)
            self.tip.position = self.anchor + d / np.linalg.norm(d) * imp.length * self.arrow_scale
            self.tip.visible = True
        tip = np.asarray(self.tip.position, dtype=np.float64)
        r = 0.04 * self.arrow_scale
        self.arrow = self.server.scene.add_arrows("/impulse/arrow", points=np.array([[self.anchor, tip]]),
                                                  colors=(255, 200, 0), shaft_radius=r, head_radius=2.5 * r,
                                                  head_length=6 * r)

    def _arrow_moved(self) -> None:
        v = np.asarray(self.tip.position, dtype=np.float64) - self.anchor
        if np.linalg.norm(v) > 0:
            self.c.impulse.direction = tuple(float(x) for x in v / np.linalg.norm(v))
            self.c.impulse.length = float(np.linalg.norm(v) / self.arrow_scale)
        self._place_arrow()
        self.arrow_info.content = self._arrow_text()

    def _arrow_text(self) -> str:
        imp = self.c.impulse
        return (f"arrow: direction {np.round(imp.direction, 2).tolist()}, length ×{imp.length:.2f} → "
                f"force {imp.magnitude * imp.length:.3g}")

    # ---- GUI
    def _build_gui(self) -> None:
        gui, c = self.server.gui, self.c
        gui.add_markdown(f"**DecoupledGaussian** — `{c.ws.root}`")
        self.msg = gui.add_markdown("click the object in the 3D view")
        self.view = gui.add_dropdown("View", VIEWS, initial_value="raw")
        self.view.on_update(self._guard(lambda _: self._show_view()))
        with gui.add_folder("Select"):
            self.sel_info = gui.add_markdown(self._selection_text())
            self.tau = gui.add_slider("Similarity τ", min=-1.0, max=1.0, step=0.01, initial_value=c.segment_config.tau)
            self.tau.on_update(self._guard(lambda _: self._tau_changed()))
            self.accept_btn = gui.add_button("Accept", hint="run dgs segment from this click and write its outputs")
            self.accept_btn.on_click(self._guard(lambda _: self._accept()))
        with gui.add_folder("Impulse"):
            imp = c.impulse
            imp.magnitude = c.suggested_magnitude(imp.duration)
            self.arrow_info = gui.add_markdown(self._arrow_text())
            self.magnitude = gui.add_number("Force", float(f"{imp.magnitude:.3g}"), min=0.0, step=0.01,
                                            hint="force at the initial arrow length (config units, simulation space)")
            self.start = gui.add_number("Start (s)", imp.start_time, min=0.0, step=0.01)
            self.duration = gui.add_number("Duration (s)", imp.duration, min=0.0, step=0.01)
            self.material = gui.add_dropdown("Material", tuple(MATERIALS), initial_value=imp.material)
            for h in (self.magnitude, self.start, self.duration, self.material):
                h.on_update(self._guard(lambda _: self._impulse_fields()))
            self.sim_btn = gui.add_button("Simulate")
            self.sim_btn.on_click(self._guard(lambda _: self._simulate()))
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.frame.on_update(self._guard(lambda _: self._show_frame()))
            self.play_btn = gui.add_button("Play", disabled=True)
            self.play_btn.on_click(self._guard(lambda _: threading.Thread(target=self._play, daemon=True).start()))
            self.save_btn = gui.add_button("Save config")
            self.save_btn.on_click(self._guard(lambda _: self._save()))
            self.command = gui.add_markdown("")

    def _show_view(self) -> None:
        cloud, tint = self.c.view_cloud(self.view.value)
        self._put_splats(cloud, tint)

    def _refresh_selection(self) -> None:
        self.sel_info.content = self._selection_text()
        self.anchor = self.c.object_centre()
        self._place_arrow(reset=not self.tip.visible)
        if self.c.features_cloud is not None:
            self._set_and_show(self.view, "segmented", self._show_view)

    @staticmethod
    def _set_and_show(handle, value, show) -> None:
        """viser calls on_update synchronously, and only when the value changes: show once either way."""
        if handle.value != value:
            handle.value = value
        else:
            show()

    def _on_click(self, event) -> None:
        # viser also reports a click on a frustum as a scene click with the same ray; that one snaps, not selects
        time.sleep(0.05)
        if tuple(event.ray_direction) in self.node_rays:
            self.node_rays.remove(tuple(event.ray_direction))
            return
        self._message(f"selecting… (ray from {np.round(event.ray_origin, 3).tolist()})")
        result = self.c.click(event.ray_origin, event.ray_direction)
        c = result.click
        if result.selection is None:
            self._message(f"clicked {np.round(result.point, 3).tolist()} = view {c.view} pixel ({c.x:.1f}, {c.y:.1f}); "
                          "no features yet: Accept segments from this click")
        else:
            self._message(f"Accept runs `{self.c.segment_command()}`")
        self._refresh_selection()

    def _tau_changed(self) -> None:
        if self.c.set_tau(self.tau.value) is not None:
            self._refresh_selection()
        self.sel_info.content = self._selection_text()

    def _accept(self) -> None:
        command = self.c.segment_command()
        self.c.accept()
        self._message(f"running `{command}`…")

    def _impulse_fields(self) -> None:
        imp = self.c.impulse
        imp.magnitude, imp.start_time = float(self.magnitude.value), float(self.start.value)
        imp.duration = float(self.duration.value)
        imp.material = str(self.material.value)
        self.arrow_info.content = self._arrow_text()

    def _simulate(self) -> None:
        self.c.simulate()
        self.progress.value, self.progress.visible = 0.0, True
        self._message("simulating…")

    def _save(self) -> None:
        path, command = self.c.save_config()
        self.command.content = f"wrote `{path}`; reproduce with:\n\n`{command}`"

    def _show_frame(self) -> None:
        if not self.frames:
            return
        scene = self.c.restored.get("scene")
        obj = self.frames[int(self.frame.value)]
        self._put_splats(obj if scene is None else GaussianCloud.concat([scene, obj]))

    def _play(self) -> None:
        for i in range(len(self.frames)):
            self.frame.value = i
            time.sleep(0.08)

    # ---- background jobs
    def _poll_jobs(self) -> None:
        """Progress bars and job endings, twice a second."""
        seen: dict = {}
        while True:
            time.sleep(0.5)
            for name, job in list(self.c.jobs.items()):
                if job.state == "running":
                    if name == "simulate":
                        self.progress.value = 100.0 * job.progress
                    continue
                if seen.get(name) is job:
                    continue
                seen[name] = job
                self._guard(self._job_finished)(name, job)

    def _job_finished(self, name: str, job) -> None:
        if job.state == "failed":
            self.progress.visible = False
            self._message(f"**{name} failed:** {job.error}")
            return
        if name == "segment":
            m = job.result.metrics
            self._message(f"segment done: {m['object_gaussians']} of {m['gaussians']} Gaussians → "
                          f"`{job.result.object_ply}`; rerun `dgs decouple {self.c.ws.root}` to restore from it")
            self._refresh_selection()
        elif name == "simulate":
            self.progress.value = 100.0
            self.frames = self.c.frames()
            self.frame.max, self.frame.disabled, self.play_btn.disabled = len(self.frames) - 1, False, False
            self._message(f"simulated {job.result.n_frames} frames → `{job.result.video}`; scrub or Play")
            self._set_and_show(self.frame, 0, self._show_frame)

    def stop(self) -> None:
        self.server.stop()


def serve(workspace: str | Path, host: str = "127.0.0.1", port: int = 8080, device: str = "cpu", seed: int = 0,
          fall_depth: float = 1.0) -> None:
    """Serve the page until interrupted."""
    import_viser()
    page = ViewerPage(ViewerController(workspace, device, seed, fall_depth), host, port)
    shown_host = "localhost" if host == "127.0.0.1" else host
    log.info(f"dgs view: open http://{shown_host}:{page.server.get_port()} (Ctrl-C stops)")
    try:
        while True:
            time.sleep(3600)
    finally:
        page.stop()
