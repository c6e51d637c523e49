"""An inward-facing 360° capture trains about as well as a forward-facing one of the same room.

The room: a wave-coloured floor and four walls, a table top and a box on it.
The 360° rig circles the table with the walls behind every camera (each wall is
background in some views and right behind the camera in the opposite ones);
the forward-facing rig looks at the table from a 90° arc. Both start from the
same noisy subset of the scene's splat centres and train for the same steps.
"""
import math

import numpy as np

from decoupled_gaussian import log
from decoupled_gaussian.cameras import Camera, look_at
from decoupled_gaussian.io.dataset import write_dataset
from decoupled_gaussian.prepare.config import PrepareConfig
from decoupled_gaussian.prepare.densify import DensifyConfig
from decoupled_gaussian.prepare.stage import prepare
from synthetic import box_faces, render_photos, splats

W, H = 64, 48


def room():
    walls = box_faces([0, 0, 1.25], [3.0, 3.0, 1.25], 0.09, open_faces=("+z",))
    table = box_faces([0, 0, 0.68], [0.6, 0.6, 0.02], 0.05)
    block = box_faces([0.1, 0, 0.85], 0.15, 0.03)
    return np.concatenate([walls, table, block])


def rig(azimuths_deg) -> list[Camera]:
    f = 0.8 * W
    return [Camera(f"v{i:03d}", f, f, W / 2, H / 2, W, H,
                   look_at([1.8 * math.cos(math.radians(a)), 1.8 * math.sin(math.radians(a)), 1.4], [0, 0, 0.75],
                           [0, 0, 1]))
            for i, a in enumerate(azimuths_deg)]


def capture(root, cameras, points, seed: int = 0):
    render_photos(root / "images", cameras, splats(points, 0.05))
    rng = np.random.default_rng(seed)
    init = points[rng.choice(len(points), len(points) // 3, replace=False)] + rng.normal(0, 0.02, (len(points) // 3, 3))
    write_dataset(root, cameras, init, np.full((len(init), 3), 128, np.uint8), meta={"background": [0.5, 0.5, 0.5]})
    return root


def test_360_capture_trains_within_5_db_of_forward_facing(tmp_path):
    """800 steps each: 24.2 dB around, 28.6 dB ahead (before the exposure gauge was held: 23.3 and 25.4; at
    400 steps 19.6 and 23.1). The room all round holds four walls of detail where the arc sees one and a
    half, with the same Gaussian cap and steps; how much of the gap is that is open (issue 18's note). The
    bound catches a 360° capture that fails outright, as the degenerate bonsai poses did (13 dB)."""
    log.set_quiet(True)
    points = room()
    around = capture(tmp_path / "around", rig(np.linspace(0, 360, 24, endpoint=False)), points)
    ahead = capture(tmp_path / "ahead", rig(np.linspace(-45, 45, 24)), points)
    psnr = {}
    for name, root in (("around", around), ("ahead", ahead)):
        config = PrepareConfig(iterations=800, densify=DensifyConfig(max_gaussians=30_000))
        psnr[name] = prepare(root, tmp_path / f"ws_{name}", config).metrics
    assert psnr["around"]["heldout_psnr"] >= psnr["ahead"]["heldout_psnr"] - 5.0
    assert psnr["around"]["heldout_psnr"] >= psnr["around"]["init_heldout_psnr"] + 6.0
