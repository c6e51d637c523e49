"""Stage sizes in one place: quality presets sized by the capture, and the time each stage is expected to take.

A capture's sizes follow from what it holds, not from the demo: training
steps from the number of views (passes over the capture), the Gaussian cap from
the pixels of one view, the Poisson and TSDF grids from the image resolution.
``high`` is the paper's settings (3DGS's 30k steps, 3000 carving and 1000 scene
steps). The demo keeps its own size (``RunSize()``'s defaults), small enough
for its 10-minute budget.

The time estimates are a throughput model with constants measured on the
2-core development CPU (``docs/decisions.md``, "Stage time model"); ``dgs run``
prints them before it starts and reports the time taken beside them.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

from .cameras import split_views
from .configs import load_config_file
from .errors import UserError

QUALITIES = ("draft", "default", "high")


@dataclass(frozen=True)
class RunSize:
    """How big each stage runs; the defaults are the demo's, which fit its 10-minute budget on a 2-core CPU."""

    resolution: int = 64
    """Image width and height of the generated demo scene."""
    views: int = 24
    """Training views of the generated demo scene."""
    novel_views: int = 8
    """Object ground-truth views of the generated demo scene."""
    prepare_iterations: int = 1000
    max_gaussians: int = 25_000
    """Cap of the prepare stage's densification."""
    segment_iterations: int = 200
    """Affinity feature training steps."""
    object_iterations: int = 300
    """Object opacity/SH fine-tuning (carving) steps of the decouple stage."""
    scene_iterations: int = 200
    """Scene patch texture fine-tuning steps of the decouple stage."""
    poisson_depth: int = 6
    """Poisson octree depth (64³): the object's interior points, at this grid's spacing, are also its Gaussians."""
    tsdf_resolution: int = 64
    n_grid: int = 48
    """Simulation grid cells per side."""
    frames: int = 40
    """Simulated (and rendered) frames."""
    video_size: int = 160
    """Width of the simulation video (its height keeps the training views' aspect)."""

    def prepare_config(self, seed: int = 0):
        """The prepare stage's config at these sizes (its other settings at their defaults)."""
        from .prepare.config import PrepareConfig
        from .prepare.densify import DensifyConfig

        return PrepareConfig(iterations=self.prepare_iterations, seed=seed,
                             densify=DensifyConfig(max_gaussians=self.max_gaussians))

    def segment_config(self, seed: int = 0):
        from .segment.config import SegmentConfig

        return SegmentConfig(feature_iterations=self.segment_iterations, seed=seed)

    def decouple_config(self, seed: int = 0):
        from .restore.config import DecoupleConfig

        return DecoupleConfig(object_iterations=self.object_iterations, scene_iterations=self.scene_iterations,
                              poisson_depth=self.poisson_depth, tsdf_resolution=self.tsdf_resolution, seed=seed)

    def validate(self) -> None:
        """Step counts are at least 0, other sizes at least 1, and every stage config they make validates: checked
        before the first stage, not when a later one starts hours into a run."""
        for f in fields(self):
            least = 0 if f.name.endswith("_iterations") else 1
            if getattr(self, f.name) < least:
                raise UserError(f"run settings: {f.name} must be at least {least}, got {getattr(self, f.name)}")
        for config in (self.prepare_config(), self.segment_config(), self.decouple_config()):
            config.validate()

    @classmethod
    def tiny(cls) -> "RunSize":
        """The end-to-end test's size: every stage runs, nothing converges."""
        return cls(resolution=40, views=10, novel_views=4, prepare_iterations=60, max_gaussians=10_000,
                   segment_iterations=30, object_iterations=20, scene_iterations=10, poisson_depth=5,
                   tsdf_resolution=32, n_grid=24, frames=6, video_size=48)


SCENE_ONLY = ("resolution", "views", "novel_views")
"""RunSize fields that only shape the generated demo scene; a capture has its own images."""


@dataclass(frozen=True)
class CaptureShape:
    """What a capture's stage sizes are derived from."""

    width: int
    height: int
    views: int
    """Training views (the held-out ones excluded)."""

    @classmethod
    def of(cls, cameras, test_every: int = 8) -> "CaptureShape":
        train, _ = split_views(cameras, test_every)
        return cls(max(c.width for c in cameras), max(c.height for c in cameras), len(train))


# passes over the training views, Gaussians per pixel of one view, Poisson octree depth below log2(image width)
# and its ceiling: the object's interior points sit at the Poisson grid's spacing and become its Gaussians and
# its simulation particles, and the indicator grids are dense (2^depth)³ float64, so depth 8 means ~1–2.5M
# interior Gaussians and ~4 GB of grids, depth 9 ~10–20M and ~30 GB
_PRESETS = {
    "draft": dict(passes=20, per_pixel=0.5, depth_below=3, max_depth=6, segment_passes=3, object=300, scene=100,
                  n_grid=48, frames=40),
    "default": dict(passes=70, per_pixel=2.0, depth_below=2, max_depth=7, segment_passes=5, object=1000, scene=300,
                    n_grid=64, frames=60),
    "high": dict(passes=None, per_pixel=4.0, depth_below=1, max_depth=8, segment_passes=10, object=3000, scene=1000,
                 n_grid=96, frames=90),
}


def size_for_capture(shape: CaptureShape, quality: str = "default") -> RunSize:
    """The stage sizes of ``quality`` for a capture of ``shape`` (``high``: the paper's)."""
    if quality not in QUALITIES:
        raise UserError(f"--quality must be one of {', '.join(QUALITIES)}, got '{quality}'")
    p = _PRESETS[quality]
    pixels = shape.width * shape.height
    iterations = 30_000 if p["passes"] is None else int(min(30_000, max(1000, p["passes"] * shape.views)))
    depth = int(min(p["max_depth"], max(5, round(math.log2(max(shape.width, shape.height))) - p["depth_below"])))
    return RunSize(
        prepare_iterations=iterations,
        max_gaussians=int(max(50_000 if quality != "high" else 1_000_000, p["per_pixel"] * pixels)),
        segment_iterations=int(max(200, p["segment_passes"] * shape.views)),
        object_iterations=p["object"], scene_iterations=p["scene"],
        poisson_depth=depth, tsdf_resolution=2 ** depth,
        n_grid=p["n_grid"], frames=p["frames"], video_size=int(min(shape.width, 960)),
    )


def add_quality_flag(parser, what: str) -> None:
    """The --quality flag every computing stage takes; ``what`` names the sizes it sets there."""
    parser.add_argument("--quality", choices=QUALITIES, default="default",
                        help=f"{what} sized by the capture (draft, default, high = the paper's); ignored with --config")


def workspace_size(workspace: str | Path, quality: str) -> RunSize | None:
    """The preset for a prepared workspace's capture (its training views at their training resolution); None
    when ``workspace`` is not prepared, so that the stage itself reports what is missing."""
    from .workspace import Workspace

    ws = Workspace(workspace)
    if not ws.prepare.info.exists():
        return None
    return size_for_capture(CaptureShape.of(ws.cameras()), quality)


def read_size_overrides(path: str | Path) -> dict:
    """``--settings FILE``: the single sizes it sets over a preset (keys: the 'size' block of OUT/report.json),
    checked; apply them with ``dataclasses.replace(size, **overrides)``."""
    try:  # unreadable files, unknown keys, bad types and values: one line naming the file
        load_config_file(path, RunSize, "run settings").validate()
    except UserError as e:
        raise UserError(f"{path}: {e}" if str(path) not in str(e) else str(e)) from None
    given = json.loads(Path(path).read_text())
    scene_only = sorted(k for k in SCENE_ONLY if k in given)
    if scene_only:
        raise UserError(f"{path}: run settings: {', '.join(scene_only)} only shape the generated demo scene; "
                        f"a capture keeps its own images (use --downscale)")
    return given


# --- the stage time model (seconds on the 2-core development CPU; docs/decisions.md "Stage time model")
_STEP_S = dict(base=0.03, per_megapixel=2.5, per_million_gaussians=0.87)
"""A prepare step: constant + image pixels + the Gaussians it renders (on average ~60 % of the cap)."""
_CARVE_SHARE = 0.5
"""A carving or scene-texture step against a prepare step at the same size: it renders the object or the patch
alone."""


def _step_s(pixels: int, gaussians: float) -> float:
    return (_STEP_S["base"] + _STEP_S["per_megapixel"] * pixels / 1e6
            + _STEP_S["per_million_gaussians"] * gaussians / 1e6)


def estimate_stage_s(size: RunSize, shape: CaptureShape) -> dict:
    """Expected seconds per stage of ``dgs run`` at ``size`` on a capture of ``shape``."""
    pixels = shape.width * shape.height
    gaussians = 0.6 * size.max_gaussians
    prepare = size.prepare_iterations * _step_s(pixels, gaussians)
    segment = size.segment_iterations * _step_s(pixels, gaussians) + 1.0 * shape.views
    object_gaussians = 0.1 * gaussians + 8 ** (size.poisson_depth - 6) * 1.5e4
    decouple = (size.object_iterations + size.scene_iterations) * _CARVE_SHARE * _step_s(pixels, object_gaussians) \
        + 8 ** (size.poisson_depth - 6) * 6.0 + (size.tsdf_resolution / 64) ** 3 * 3.0 * shape.views / 24
    simulate = size.frames * (0.6 * (size.n_grid / 48) ** 3 + 0.002 * size.video_size)
    return {"prepare": prepare, "segment": segment, "decouple": decouple, "simulate": simulate}


def format_plan(size: RunSize, shape: CaptureShape, quality: str, estimate: dict) -> str:
    """The plan ``dgs run`` prints before it starts."""
    def mins(s):
        return f"{s / 60:.0f} min" if s >= 90 else f"{s:.0f} s"

    rows = [
        ("prepare", f"{size.prepare_iterations} steps, ≤ {size.max_gaussians:,} Gaussians"),
        ("segment", f"{size.segment_iterations} feature steps"),
        ("decouple", f"Poisson depth {size.poisson_depth}, TSDF {size.tsdf_resolution}³, "
                     f"{size.object_iterations} carving + {size.scene_iterations} scene steps"),
        ("simulate", f"grid {size.n_grid}³, {size.frames} frames, video {size.video_size} px wide"),
    ]
    lines = [f"plan ({quality}, {shape.views} training views at {shape.width}×{shape.height}); "
             f"estimated {mins(sum(estimate.values()))} on a 2-core CPU:"]
    lines += [f"  {name:<9} ~{mins(estimate[name]):>7}  {what}" for name, what in rows]
    return "\n".join(lines)
