"""Quality presets: stage sizes follow the capture, --settings overrides single sizes, dgs run prints its plan."""
import dataclasses
import json

import pytest

from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.presets import (
    CaptureShape,
    estimate_stage_s,
    format_plan,
    read_size_overrides,
    size_for_capture,
)


def test_sizes_follow_the_capture():
    small, large = CaptureShape(200, 133, 64), CaptureShape(400, 266, 64)
    a, b = size_for_capture(small), size_for_capture(large)
    assert b.max_gaussians == pytest.approx(4 * a.max_gaussians, rel=0.01)  # per pixel of a view
    assert b.poisson_depth == a.poisson_depth + 1 and b.tsdf_resolution == 2 * a.tsdf_resolution
    assert size_for_capture(CaptureShape(1600, 1066, 64)).poisson_depth == 7  # dense grids: capped
    assert b.prepare_iterations == 70 * 64  # passes over the training views
    assert size_for_capture(CaptureShape(400, 266, 32)).prepare_iterations == 70 * 32
    assert b.video_size == 400


def test_qualities_are_ordered_and_high_is_the_papers():
    shape = CaptureShape(400, 266, 64)
    draft, default, high = (size_for_capture(shape, q) for q in ("draft", "default", "high"))
    for field in ("prepare_iterations", "max_gaussians", "object_iterations", "scene_iterations", "poisson_depth",
                  "n_grid"):
        assert getattr(draft, field) < getattr(default, field) < getattr(high, field), field
    assert (high.prepare_iterations, high.object_iterations, high.scene_iterations) == (30_000, 3000, 1000)
    est = [sum(estimate_stage_s(s, shape).values()) for s in (draft, default, high)]
    assert est[0] < est[1] < est[2]
    with pytest.raises(UserError, match="--quality must be one of"):
        size_for_capture(shape, "best")


def test_settings_override_single_sizes(tmp_path):
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"prepare_iterations": 123}))
    base = size_for_capture(CaptureShape(400, 266, 64))
    size = dataclasses.replace(base, **read_size_overrides(f))
    assert size.prepare_iterations == 123 and size.max_gaussians == base.max_gaussians
    plan = format_plan(size, CaptureShape(400, 266, 64), "default", estimate_stage_s(size, CaptureShape(400, 266, 64)))
    assert "123 steps" in plan and "64 training views at 400×266" in plan


def test_dgs_run_prints_the_plan_and_checks_clicks_before_it_starts(tmp_path, capsys):
    from synthetic import plane_dataset

    root = plane_dataset(tmp_path / "plane", n_views=9, res=48)
    out = tmp_path / "out"
    assert main(["run", str(root), str(out), "--click", "0:20,20", "--quality", "draft", "--plan-only"]) == 0
    err = capsys.readouterr().err
    assert "plan (draft, 7 training views at 48×48)" in err and "1000 steps" in err  # the 1000-step floor
    assert main(["run", str(root), str(out), "--click", "0:20,20", "--click", "0:99,20"]) == 2
    assert "pixel outside the 48x48 image of view 0" in capsys.readouterr().err  # refused before any training
    assert not out.exists()


def test_stage_flags_win_over_the_preset():
    from decoupled_gaussian.cli import build_parser
    from decoupled_gaussian.commands.restore import config_from_args

    size = size_for_capture(CaptureShape(400, 266, 64), "draft")
    args = build_parser().parse_args(["decouple", "ws", "--object-iterations", "7"])
    c = config_from_args(args, size)
    assert (c.object_iterations, c.scene_iterations, c.poisson_depth, c.tsdf_resolution) == (
        7, size.scene_iterations, size.poisson_depth, size.tsdf_resolution)
