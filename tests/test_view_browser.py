"""``dgs view`` end to end in headless Chromium: the page renders the Gaussians and a click selects.

Needs the view extra (``pip install -e '.[view]'``: viser, playwright) and
Debian's Chromium (``apt-get install -y chromium``); the Makefile's set-up
installs both, Chromium only when run as root. Playwright drives that binary
through ``executable_path``, so no browser download is needed. WebGL runs on
SwiftShader (software GL). Skips when any of them is absent.
"""
import re
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_VIEW_EXTRA = "the view extra is not installed: pip install -e '.[view]'"
W, H = 900, 600


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for_port(port: int, proc: subprocess.Popen, log, timeout: float = 40.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            log.seek(0)
            pytest.fail(f"dgs view exited with {proc.returncode}:\n{log.read()[-2000:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    pytest.fail(f"dgs view did not open port {port} within {timeout:.0f} s")


def _projected(point, position, target, up, fov) -> tuple[float, float]:
    """Pixel of ``point`` in a W×H canvas of a camera at ``position`` looking at ``target`` (vertical ``fov``)."""
    from decoupled_gaussian.cameras import look_at

    w2c = look_at(position, target, np.asarray(up))  # OpenCV axes: y down on screen
    p = w2c[:3, :3] @ point + w2c[:3, 3]
    f = (H / 2) / np.tan(fov / 2)
    return W / 2 + f * p[0] / p[2], H / 2 + f * p[1] / p[2]


def _sphere_pixels(page, sphere_rgb, timeout: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """``(page [H, W, 3] RGB in [0, 1], its sphere-coloured pixels [H, W])`` once SwiftShader has drawn the splats.

    They arrive and are drawn over several frames, seconds apart on a busy CPU, so one screenshot after a fixed
    wait can catch a few dozen of the sphere's pixels. Drawn means the count is above zero and two screenshots a
    second apart agree on it.
    """
    import cv2

    def shot():
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB).astype(float) / 255
        return img, np.linalg.norm(img - np.asarray(sphere_rgb), axis=-1) < 0.2

    img, green = shot()
    t0 = time.time()
    while time.time() - t0 < timeout:
        time.sleep(1.0)
        before = int(green.sum())
        img, green = shot()
        if before and int(green.sum()) == before:
            break
    return img, green


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is absent (Debian: apt-get install -y chromium)")
def test_page_renders_and_a_click_on_the_object_selects_it(tmp_path):
    pytest.importorskip("viser", reason=NO_VIEW_EXTRA)
    sync_api = pytest.importorskip("playwright.sync_api", reason=NO_VIEW_EXTRA)
    from decoupled_gaussian.segment.config import SegmentConfig
    from decoupled_gaussian.segment.masks import MaskDir
    from decoupled_gaussian.segment.select import Click
    from decoupled_gaussian.segment.stage import segment
    from decoupled_gaussian.view.controller import ViewerController
    from synthetic_objects import SPHERE_RGB, object_scene

    scene = object_scene(tmp_path, n_views=6, res=48)
    segment(scene.workspace, MaskDir(scene.dataset / "masks"), SegmentConfig(feature_iterations=40),
            [Click(0, 24.0, 24.0)])
    n_object = int(scene.labels.sum())
    # where the page's first view (ViewerController.initial_view) puts the object's centre
    c = ViewerController(scene.workspace)
    pose = c.initial_view()
    u, v = _projected(c.object_centre(), pose["position"], pose["look_at"], pose["up"], pose["fov"])

    port = _free_port()
    log = open(tmp_path / "server.log", "w+")
    proc = subprocess.Popen([sys.executable, "-m", "decoupled_gaussian.cli", "view", str(scene.workspace),
                             "--port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        _wait_for_port(port, proc, log)
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--use-gl=swiftshader",
                                        "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
            page = browser.new_page(viewport={"width": W, "height": H})
            page.goto(f"http://127.0.0.1:{port}")
            page.get_by_text("selection: none").wait_for(timeout=30_000)
            img, green = _sphere_pixels(page, SPHERE_RGB)
            assert img.std() > 0.1  # not a blank page: the panel, the plane and the sphere give 0.19
            ys, xs = np.nonzero(green)
            assert len(xs) > 1300, "the green sphere's Gaussians are not drawn"  # its disc covers 2680 px
            assert abs(xs.mean() - u) < 0.02 * W and abs(ys.mean() - v) < 0.02 * H  # where the camera puts it (2 px)

            page.mouse.click(u, v)
            info = page.get_by_text(re.compile(r"selection: \d+ of"))
            info.wait_for(timeout=30_000)
            selected = int(re.search(r"selection: (\d+) of", info.inner_text()).group(1))
            assert 0.9 * n_object < selected < 1.1 * n_object  # 478 of the sphere's 500 Gaussians
            browser.close()
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()
