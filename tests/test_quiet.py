"""``--quiet`` silences Warp too (issue 19): its start-up banner and module-load lines printed under --quiet, and
so did the note its native library prints on a machine without a CUDA driver.

Warp prints both once per process, when it initialises, so each check needs a fresh interpreter.
"""
import json
import subprocess
import sys

from decoupled_gaussian.io.ply import write_ply
from test_simulate_stage import base_config, cloud_at, lattice

BANNER = "initialized:"  # "Warp 1.19.0 initialized:", then the devices and the kernel cache
NOTE = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


def printed(*args: str) -> tuple[str, str]:
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout, out.stderr


def test_quiet_prints_nothing_from_warp(tmp_path):
    """A one-frame simulation renders its video through Warp's kernels (the solver's and the rasterizer's): under
    --quiet nothing is printed, not even the native no-CUDA-driver note (the control below shows it is printed
    here when not quiet, on a machine without a driver)."""
    write_ply(tmp_path / "obj.ply", cloud_at(lattice((-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 0.05), seed=5))
    (tmp_path / "sim.json").write_text(json.dumps(base_config(frame_num=1, metres_per_unit=1.0)))
    stdout, stderr = printed("-m", "decoupled_gaussian.cli", "--quiet", "simulate", "--object",
                             str(tmp_path / "obj.ply"), "--config", str(tmp_path / "sim.json"), "--out",
                             str(tmp_path / "out"), "--width", "8", "--height", "8")
    assert (tmp_path / "out" / "simulation.mp4").is_file() and (tmp_path / "out" / "simulation.json").is_file()
    assert stdout == "" and stderr == "", (stdout, stderr)


def test_without_quiet_warp_announces_itself():
    """The control: the same initialisation (the project's one, in WarpLauncher) prints the banner when not quiet,
    and, without a CUDA driver, the native note, so their absence above is the flag's doing."""
    stdout, stderr = printed("-c", "from decoupled_gaussian.warp_interop import WarpLauncher; WarpLauncher('cpu'); "
                             "import warp; print('cuda', warp.is_cuda_available())")
    assert BANNER in stdout and "Warp 1." in stdout, stdout
    if "cuda False" in stdout:
        assert NOTE in stderr, stderr


def test_quiet_initialisation_passes_on_what_else_was_written(tmp_path):
    """Under --quiet, Warp initialises with stderr caught to drop the native note: any other line written to
    stderr meanwhile still comes out, after it (here one written as Warp initialises), and stderr works after."""
    script = ("import sys, warp\n"
              "from decoupled_gaussian import log\n"
              "from decoupled_gaussian.warp_interop import WarpLauncher\n"
              "log.set_quiet(True)\n"
              "real = warp.init\n"
              "def init():\n"
              "    print('written while Warp initialises', file=sys.stderr)\n"
              "    real()\n"
              "warp.init = init\n"
              "WarpLauncher('cpu')\n"
              "print('after', file=sys.stderr)\n")
    stdout, stderr = printed("-c", script)
    assert stdout == "" and stderr == "written while Warp initialises\nafter\n", (stdout, stderr)
