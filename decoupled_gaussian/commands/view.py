"""``dgs view``: the workspace in a browser — select the object, aim an impulse, simulate, play it back."""
from __future__ import annotations

import argparse
from pathlib import Path

from .. import log
from ..devices import add_device_flag
from ..errors import UserError

EPILOG = """examples:
  dgs view out/demo/workspace                       # then open http://localhost:8080
  dgs view out/demo/workspace --fall-depth 6        # the demo's sim.json was made with fall depth 6
  dgs view ws --host 0.0.0.0 --port 8081            # reachable from other machines: no authentication!
From a laptop, prefer an SSH tunnel to the default 127.0.0.1: ssh -L 8080:localhost:8080 gpu-box
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "view",
        help="browser viewer: click the object, aim the impulse, simulate and play back (needs the view extra)",
        description="Serve a web page (viser) showing the workspace's Gaussians: raw, segmented, restored scene "
        "and restored object, with the training cameras as frusta (click one to snap to it). A click in the 3D "
        "view selects the object with the same function as dgs segment --click; Accept runs the segment stage "
        "from that click. An arrow gizmo at the object sets the impulse; Simulate runs the simulate stage in the "
        "background (outputs in WORKSPACE/view/simulate) and plays the frames back; Save config writes "
        "WORKSPACE/view/sim.json and prints the dgs simulate line that reproduces the run.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("workspace", type=Path, help="a prepared workspace (dgs prepare; segment and decouple optional)")
    p.add_argument("--port", type=int, default=8080, help="port of the page (default 8080)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; the page has no authentication)")
    p.add_argument("--fall-depth", type=float, default=1.0,
                   help="room below the object in the derived sim area, in object heights, as dgs simulate (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the stages the page runs")
    add_device_flag(p)
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..view.server import serve

    if not 0 < args.port < 65536:
        raise UserError(f"--port {args.port}: must be in 1..65535")
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warn(f"--host {args.host}: the page has no authentication; anyone who can reach this address "
                 "can run stages and write files in the workspace")
    serve(args.workspace, args.host, args.port, args.device, args.seed, args.fall_depth)
    return 0
