"""``--quiet`` silences Warp too (issue 19): its start-up banner and module-load lines printed under --quiet.

Warp prints the banner once per process, when it initialises, so each check needs a fresh interpreter.
"""
import json
import subprocess
import sys

from decoupled_gaussian.io.ply import write_ply
from test_simulate_stage import base_config, cloud_at, lattice

BANNER = "initialized:"  # "Warp 1.19.0 initialized:", then the devices and the kernel cache


def printed(*args: str) -> tuple[str, str]:
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout, out.stderr


def test_quiet_prints_nothing_from_warp(tmp_path):
    """A one-frame simulation renders its video through Warp's kernels (the solver's and the rasterizer's): under
    --quiet nothing is printed but the note Warp's native library gives on a machine without a CUDA driver."""
    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5))
    (tmp_path / "sim.json").write_text(json.dumps(base_config(frame_num=1, metres_per_unit=1.0)))
    stdout, stderr = printed("-m", "decoupled_gaussian.cli", "--quiet", "simulate", "--object",
                             str(tmp_path / "obj.ply"), "--config", str(tmp_path / "sim.json"), "--out",
                             str(tmp_path / "out"), "--width", "8", "--height", "8")
    assert (tmp_path / "out" / "simulation.mp4").is_file() and (tmp_path / "out" / "simulation.json").is_file()
    assert stdout == "", stdout
    assert [line for line in stderr.splitlines() if not line.startswith("Warp CUDA warning")] == [], stderr


def test_without_quiet_warp_announces_itself():
    """The control: the same initialisation (the project's one, in WarpLauncher) prints the banner when not quiet,
    so its absence above is the flag's doing."""
    stdout, _ = printed("-c", "from decoupled_gaussian.warp_interop import WarpLauncher; WarpLauncher('cpu')")
    assert BANNER in stdout and "Warp 1." in stdout, stdout
