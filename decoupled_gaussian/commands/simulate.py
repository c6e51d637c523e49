"""``dgs simulate``: MLS-MPM on the restored object(s) in the restored scene, rendered to an MP4 (paper §4.3)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from .. import log
from ..devices import add_device_flag
from ..errors import UserError
from ..io.atomic import output_folder

EPILOG = """examples:
  dgs simulate out/duck_ws --config sim.json                          # workspace: restore + segment outputs
  dgs simulate --object obj.ply --scene scene.ply --config sim.json --out out/sim --ply-every 5
  dgs simulate --object a.ply --object b.ply --config two.json --out out/pair   # one grid: they collide
  dgs simulate --object_path obj.ply --scene_path scene.ply --config sim.json --output_path out/sim \
 # gs_simulation.py flags
  dgs simulate out/truck_ws --into out/bicycle_ws --object-pose 0.2,0.1,0,45 --config sim.json --out out/ins

sim.json (PhysGaussian / DecoupledGaussian keys, in world units: g in units/s^2, E in Pa, density in kg/m^3,
boundary-condition coordinates in world units, forces in kg*unit/s^2; "units": "simulation" reads them in
the grid's box [0, grid_lim]^3 as PhysGaussian does, the default for configs with its rotation_degree etc.):
  {"material": "jelly", "E": 2e5, "nu": 0.3, "density": 200, "n_grid": 64, "substep_dt": 1e-4,
   "frame_dt": 0.04, "frame_num": 50, "g": [0, 0, -9.8], "metres_per_unit": 1,
   "boundary_conditions": [{"type": "bounding_box"},
                           {"type": "object_impulse", "force": [4, 0, 1], "num_dt": 100, "start_time": 0}],
   "init_azimuthm": 30, "init_elevation": 25, "move_camera": true, "delta_a": 1}
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the restored object in the restored scene and render an MP4 (paper §4.3)",
        description="Run MLS-MPM (Warp) on the restored object's Gaussians and interior points, with the restored "
        "scene as a sticky Dirichlet boundary and gravity from the support plane, and render frames from the "
        "config's orbiting camera. Inputs: a WORKSPACE (restore/object.ply, restore/object_interior.npy, "
        "restore/scene.ply, segment/support.json) or --object PLYs [--scene PLY] with gravity = the config's g. "
        "--into moves the object(s) into another scene, resting on its RANSAC support plane. Writes "
        "simulation.mp4, contact_sheet.png, simulation.json and, with --ply-every, frames/frame_NNNN.ply "
        "(world frame, INRIA layout, frame_0000 = initial state) to --out or WORKSPACE/simulate, all together when "
        "the run completes; they replace a previous run's outputs there, and only those.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("workspace", nargs="?", type=Path, help="a workspace with restore and segment outputs")
    p.add_argument("--config", type=Path, required=True, help="simulation config JSON")
    p.add_argument("--object", "--object_path", action="append", default=[], type=Path, metavar="PLY",
                   help="object Gaussians (repeatable: several objects on one grid; "
                   "config 'materials' block k is object k)")
    p.add_argument("--scene", "--scene_path", type=Path, metavar="PLY",
                   help="scene Gaussians (rendered, and Dirichlet boundary)")
    p.add_argument("--interior", action="append", default=[], type=Path, metavar="NPY",
                   help="dense interior points [M,3] of each --object, in order (simulated, not rendered)")
    p.add_argument("--into", type=Path, metavar="WORKSPACE_OR_PLY", help="insert the object(s) into this scene")
    p.add_argument("--object-pose", metavar="X,Y,Z[,YAW]",
                   help="with --into: where the object's base goes (target world units) and its yaw in degrees")
    p.add_argument("--object-scale", type=float, default=1.0, help="with --into: uniform scale of the object")
    p.add_argument("--keep-height", action="store_true",
                   help="with --into: keep the pose's height instead of resting the object on the support plane")
    p.add_argument("--out", "--output_path", type=Path, metavar="DIR",
                   help="output folder (default WORKSPACE/simulate)")
    p.add_argument("--ply-every", type=int, default=0, metavar="K", help="write frames/frame_NNNN.ply every K frames")
    p.add_argument("--width", type=int, help="render width (default: the reference camera's, or 320)")
    p.add_argument("--height", type=int, help="render height (default: keeps the aspect, or 240)")
    p.add_argument("--fov", type=float, default=50.0, help="horizontal field of view without a reference camera")
    p.add_argument("--white-background", action="store_true", help="render on white instead of black")
    p.add_argument("--fall-depth", type=float, default=1.0,
                   help="room below the object in the derived sim area, in object heights (default 1)")
    add_metres_per_unit_flag(p)
    p.add_argument("--seed", type=int, default=0, help="random seed (RANSAC of --into)")
    add_device_flag(p)
    p.set_defaults(func=_run)


def add_metres_per_unit_flag(p) -> None:
    """--metres-per-unit, shared by dgs simulate and dgs run."""
    p.add_argument("--metres-per-unit", type=float, metavar="M",
                   help="metres per world unit of the scene (default: the config's metres_per_unit, 1 for our "
                   "synthetic scenes, else the object is assumed 0.3 m tall)")


def parse_pose(text: str) -> tuple[tuple[float, float, float], float]:
    """``"x,y,z[,yaw]"`` → ((x, y, z), yaw_deg); raises UserError naming --object-pose."""
    try:
        v = [float(s) for s in text.split(",")]
    except ValueError:
        v = []
    if len(v) not in (3, 4) or not all(abs(x) < float("inf") for x in v):
        raise UserError(f"--object-pose {text!r}: expected x,y,z or x,y,z,yaw_deg")
    return (v[0], v[1], v[2]), (v[3] if len(v) == 4 else 0.0)


def _run(args) -> int:
    from ..simulate.config import load_config
    from ..simulate.stage import Placement, simulate_stage
    from ..simulate.video import RenderOptions

    cfg = load_config(args.config)
    if args.out is not None:
        output_folder(args.out)  # now, not when the simulation's first frame is written
    placement = None
    if args.object_pose is not None:
        pos, yaw = parse_pose(args.object_pose)
        placement = Placement(pos, yaw, args.object_scale, rest_on_plane=not args.keep_height)
    elif args.object_scale != 1.0 or args.keep_height:
        raise UserError("--object-scale and --keep-height go with --into and --object-pose")
    render = RenderOptions(width=args.width, height=args.height, fov_deg=args.fov,
                           background=(1.0, 1.0, 1.0) if args.white_background else (0.0, 0.0, 0.0),
                           ply_every=args.ply_every)
    result = simulate_stage(cfg, out=args.out, workspace=args.workspace, objects=args.object, scene=args.scene,
                            interiors=args.interior, into=args.into, placement=placement, render=render,
                            device=args.device, fall_depth=args.fall_depth, seed=args.seed,
                            config_json=json.loads(Path(args.config).read_text()),
                            metres_per_unit=args.metres_per_unit)
    log.info(f"wrote {result.video} ({result.n_frames} frames), {result.contact_sheet}"
             + (f", {len(result.frame_plys)} frame PLYs" if result.frame_plys else ""))
    return 0
