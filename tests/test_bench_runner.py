"""`dgs bench run`: metrics against analytic truth, suite validation, the stage cache, and the plumbing
of one tiny case where every method runs and every metric reaches its bound, and that case on Ray."""
import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from decoupled_gaussian.bench import metrics as M
from decoupled_gaussian.bench.lpips import WEIGHTS_SHA256
from decoupled_gaussian.bench.runner import cached, load_suite, mean_over_cases, run_suite
from decoupled_gaussian.bench.schema import LPIPS_METRICS, METHODS, METRICS
from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError

# --------------------------------------------------------------------------- metrics


def test_chamfer_of_a_set_offset_by_d_is_d():
    x, y = np.meshgrid(np.arange(10) * 0.1, np.arange(10) * 0.1)
    a = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    c = M.chamfer(a, a + [0, 0, 0.03])
    assert c["a_to_b"] == pytest.approx(0.03) and c["b_to_a"] == pytest.approx(0.03)
    assert c["mean"] == pytest.approx(0.03)


def test_object_chamfer_counts_points_inside_the_solid_as_zero():
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    samples = np.asarray(mesh.sample_points_uniformly(2000).points)
    inside = np.random.default_rng(0).uniform(0.3, 0.7, (50, 3))  # 0.3..0.7 from every face
    c = M.object_chamfer(np.r_[samples, inside], mesh, samples, height=2.0)
    assert c["centres_to_solid"] == pytest.approx(0.0, abs=1e-6)
    assert c["centres_to_surface"] > 0.3 * 50 / 2050 * 0.9  # the inside points are 0.3..0.5 from the surface
    assert c["chamfer_solid"] == pytest.approx(0.0, abs=1e-6)


def test_pooled_psnr_of_a_known_mse_and_its_mask():
    truth = torch.full((8, 8, 3), 0.5)
    render = truth + 0.1  # MSE 0.01 -> 20 dB
    assert M.pooled_psnr([render], [truth]) == pytest.approx(20.0, abs=1e-4)
    half = render.clone()
    half[:, 4:] = truth[:, 4:]  # only the left half is wrong
    mask = torch.zeros(8, 8, dtype=torch.bool)
    mask[:, :4] = True
    assert M.pooled_psnr([half], [truth], [mask]) == pytest.approx(20.0, abs=1e-4)
    assert M.pooled_psnr([half], [truth]) == pytest.approx(-10 * math.log10(0.005), abs=1e-4)


def test_masked_ssim_is_one_for_equal_images_and_matches_skimage_on_the_full_image():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    a = rng.uniform(size=(24, 24, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1).astype(np.float32)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    assert M.masked_ssim([ta], [ta], [torch.ones(24, 24, dtype=torch.bool)]) == pytest.approx(1.0)
    ref = structural_similarity(a, b, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False)
    # skimage crops the borders; ours zero-pads as 3DGS does: compare on the interior
    inner = torch.zeros(24, 24, dtype=torch.bool)
    inner[5:-5, 5:-5] = True
    assert M.masked_ssim([ta], [tb], [inner]) == pytest.approx(ref, abs=0.02)


def test_rest_pose_error_of_a_known_rotation_and_shift():
    pts = np.random.default_rng(1).normal(size=(200, 3))
    pts -= pts.mean(0)  # centred: the rotation leaves the centroid in place
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    gt_end = pts + [1.0, 0, 0]
    end = pts @ R.T + [1.0, 0.3, 0.4]
    pos, rot = M.rest_pose_error(pts, end, pts, gt_end)
    assert pos == pytest.approx(0.5, abs=1e-9)
    assert rot == pytest.approx(30.0, abs=1e-6)
    assert M.rotation_angle_deg(-np.eye(3) @ np.diag([1, 1, -1.0])) == pytest.approx(180.0)


def test_flow_epe_of_a_known_shift():
    import cv2

    rng = np.random.default_rng(2)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (96, 96, 3)).astype(np.float32), (0, 0), 2.0)
    tex = ((tex - tex.min()) / (tex.max() - tex.min()) * 255).astype(np.uint8)
    shifted = np.roll(tex, 2, axis=1)  # everything moves 2 px right
    assert M.flow_epe([tex, tex], [tex, tex]) == pytest.approx(0.0, abs=1e-3)
    flow = M.dis_flow(tex, shifted)[16:-16, 16:-16]
    assert np.median(flow[..., 0]) == pytest.approx(2.0, abs=0.2) and abs(np.median(flow[..., 1])) < 0.2
    assert M.flow_epe([tex, shifted], [tex, tex]) == pytest.approx(2.0, abs=0.5)


# --------------------------------------------------------------------------- suite and cache


def _write(path, data):
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("suite, words", [
    ({"cases": [{"name": "a", "decouple": {"poisson_dept": 5}}]}, ["cases[0] (a).decouple", "poisson_dept"]),
    ({"cases": [{"name": "a", "scenery": {}}]}, ["cases[0] (a)", "scenery"]),
    ({"cases": [{"name": "a"}], "method": ["ours"]}, ["method"]),
    ({"cases": [{"name": "a"}], "methods": ["ours", "mine"]}, ["methods", "mine"]),
    ({"cases": [{"name": "a"}, {"name": "a"}]}, ["cases[1]", "duplicate"]),
    ({"cases": []}, ["cases"]),
    ({"cases": [{"name": "a", "decouple": {"poisson_depth": 2}}]}, ["cases[0] (a).decouple", "poisson_depth"]),
    ({"defaults": {"drop": {"hieght": 1}}, "cases": [{"name": "a"}]}, ["drop", "hieght"]),
    ({"cases": [{"name": "a", "scene": {"objects": ["dukc"]}}]}, ["cases[0] (a).scene", "dukc"]),
])
def test_suite_errors_name_the_file_and_the_field(tmp_path, suite, words):
    path = _write(tmp_path / "suite.json", suite)
    with pytest.raises(UserError) as e:
        load_suite(path)
    assert str(path) in str(e.value) and all(w in str(e.value) for w in words), str(e.value)


def test_suite_defaults_merge_under_case_settings(tmp_path):
    path = _write(tmp_path / "s.json", {"methods": ["ours"],
                                        "defaults": {"prepare": {"iterations": 5, "densify": {"max_gaussians": 7}}},
                                        "cases": [{"name": "a", "prepare": {"densify": {"grad_threshold": 0.1}}}]})
    cfg = load_suite(path).cases[0].config("prepare")
    assert (cfg.iterations, cfg.densify.max_gaussians, cfg.densify.grad_threshold) == (5, 7, 0.1)


def test_shipped_suites_are_valid():
    from pathlib import Path

    root = Path(__file__).parent.parent / "benchmarks" / "suites"
    default = load_suite(root / "default.json")
    assert len(default.cases) >= 6 and sum(len(c.config("scene").objects) == 2 for c in default.cases) >= 2
    assert len(load_suite(root / "smoke.json").cases) == 1


def test_wide_suite_goes_beyond_the_default_and_every_scene_settles():
    """The wide suite (issue 21): at least 8 cases outside the default suite, other random_urdfs objects,
    every support, several seeds and two objects together; each scene's objects come to rest on its support
    (settle_scene raises otherwise), which is what make-scene would meet first."""
    from pathlib import Path

    from decoupled_gaussian.synthetic.config import SUPPORTS
    from decoupled_gaussian.synthetic.physics import settle_scene

    root = Path(__file__).parent.parent / "benchmarks" / "suites"
    wide, default = load_suite(root / "wide.json"), load_suite(root / "default.json")
    scenes = [c.config("scene") for c in wide.cases]
    assert len(wide.cases) >= 8 and wide.methods == default.methods
    assert not {(s.objects, s.support, s.seed) for s in scenes} & \
        {(c.config("scene").objects, c.config("scene").support, c.config("scene").seed) for c in default.cases}
    assert {s.support for s in scenes} == set(SUPPORTS)
    assert len({o for s in scenes for o in s.objects if o.startswith("random_urdfs/")}) >= 5
    assert len({s.seed for s in scenes}) == len(scenes) and sum(len(s.objects) == 2 for s in scenes) >= 2
    for case, scene in zip(wide.cases, scenes):
        settled = settle_scene(scene)
        settled.close()
        assert len(settled.objects) == len(scene.objects), case.name


def test_cache_reruns_a_stage_only_when_its_settings_change(tmp_path):
    calls = []

    def run(d):
        calls.append(d)
        (d / "out.txt").write_text("x")
        return {"value": len(calls)}

    t = {}
    a = cached(tmp_path / "s", {"k": 1}, run, t, "s")
    b = cached(tmp_path / "s", {"k": 1}, run, t, "s")
    assert a == b and len(calls) == 1
    c = cached(tmp_path / "s", {"k": 2}, run, t, "s")
    assert len(calls) == 2 and c["value"] == 2 and c["key"] != a["key"]


def test_mean_over_cases_skips_nulls_and_keeps_all_null_as_null():
    cases = {"a": {"ours": {"scene_cd": 1.0, "object_cd": None}}, "b": {"ours": {"scene_cd": 3.0, "object_cd": None}}}
    mean = mean_over_cases(cases)
    assert mean["ours"]["scene_cd"] == 2.0 and mean["ours"]["object_cd"] is None


# --------------------------------------------------------------------------- plumbing (one tiny case)

TINY = {
    "name": "tiny",
    "defaults": {
        "scene": {"views": 10, "novel_views": 2, "resolution": 40},
        "prepare": {"iterations": 40, "densify": {"max_gaussians": 6000}},
        "segment": {"feature_iterations": 15},
        "decouple": {"object_iterations": 5, "scene_iterations": 5, "poisson_depth": 5, "tsdf_resolution": 24,
                     "conflict_iterations": 2},
        "vrgs": {"iterations": 5},
        "gt_object": {"iterations": 5, "edge_fraction": 0.08},
        "drop": {"n_grid": 16, "frame_num": 2, "views": 1},
        "eval": {"mesh_samples": 2000},
    },
    "cases": [{"name": "duck_table", "scene": {"objects": ["duck"], "support": "table"}}],
}
# The (lower, upper) bound every method that reports a metric must reach on the tiny case, with a margin past the
# worst method. In brackets the span measured over the methods, the worst one named. Units: dB, SSIM, Chamfer in ‰
# of the scene extent, optical-flow error in px, rest position in scene units, rest rotation in degrees.
BOUNDS = {
    "scene_psnr_mask": (25.0, math.inf),  # [27.6 vrgs .. 30.3]
    "scene_psnr_full": (25.0, math.inf),  # [27.5 vrgs .. 29.1]
    "scene_ssim_mask": (0.7, 1.0),  # [0.80 vrgs .. 0.89]
    "scene_cd": (0.0, 10.0),  # [3.2 .. 6.9 vrgs]
    "object_psnr": (14.0, math.inf),  # [16.7 ours_no_joint .. 20.4]
    "object_ssim": (0.6, 1.0),  # [0.72 ours_no_joint .. 0.89]
    "object_cd": (0.0, 25.0),  # [8.8 .. 16.5 ours_no_dense]
    "sim_psnr": (17.0, math.inf),  # [20.1 ours_no_proxy .. 24.7]
    "sim_ssim": (0.7, 1.0),  # [0.80 ours_no_joint .. 0.92]
    "sim_flow_epe": (0.0, 0.4),  # [0.07 .. 0.19 ours_no_joint]
    "rest_pos_err": (0.0, 0.08),  # [0.010 .. 0.039 ours_no_joint]
    "rest_rot_err_deg": (0.0, 10.0),  # [1.06 .. 5.35 ours_no_joint]
}
SCENE = ("scene_psnr_mask", "scene_ssim_mask", "scene_psnr_full", "scene_cd")
OBJECT = ("object_psnr", "object_ssim", "object_cd")
SIM = ("sim_psnr", "sim_ssim", "sim_flow_epe", "rest_pos_err", "rest_rot_err_deg")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    suite = _write(root / "tiny.json", TINY)
    out = root / "out"
    assert main(["--quiet", "bench", "run", str(suite), str(out)]) == 0
    return suite, out


def test_every_method_runs_and_every_metric_is_finite_and_in_range(tiny_run):
    _, out = tiny_run
    results = json.loads((out / "results.json").read_text())
    assert set(results) >= {"cases", "mean"} and not results["errors"]
    case = results["cases"]["duck_table"]
    assert set(case) == set(METHODS)
    applies = {m: set(SCENE + OBJECT + SIM) for m in METHODS}
    applies["physgaussian"] = applies["gic"] = set(OBJECT + SIM)
    applies["vrgs"] = set(SCENE)
    for m, values in case.items():
        assert set(values) >= set(METRICS), m
        for k in METRICS:
            v = values[k]
            if k == "seconds":  # a part of the run's wall time
                assert v is not None and 0 < v <= results["wall_s"], (m, k, v, results["wall_s"])
            elif k in applies[m]:
                lo, hi = BOUNDS[k]
                assert v is not None and lo <= v <= hi, (m, k, v)
            else:
                assert v is None, (m, k, v)
    for m, values in case.items():  # LPIPS is on by default, in every image column that applies
        for k, block in zip(LPIPS_METRICS, (SCENE, OBJECT, SIM)):
            assert (values[k] is not None and 0 < values[k] < 1) if block[0] in applies[m] else k not in values, \
                (m, k, values.get(k))
    assert results["lpips"]["sha256"] == WEIGHTS_SHA256
    assert results["mean"]["ours"]["scene_psnr_mask"] == case["ours"]["scene_psnr_mask"]
    for m in METHODS:  # a method's time is its restore step's, not an evaluation's
        stage = json.loads((out / "cases" / "duck_table" / "methods" / m / "stage.json").read_text())
        assert case[m]["seconds"] == stage["result"]["seconds"] == results["timings"]["duck_table"][f"restore/{m}"]
    table = (out / "table.md").read_text()
    for title in ("Scene Restoration", "Object Restoration", "Interaction", "PhysGaussian", "GIC", "VR-GS",
                  "w/o dense", "w/o proxy", "w/o joint", "w/o UNCE", "LPIPS"):
        assert title in table
    assert (out / "metrics.png").read_bytes()[:4] == b"\x89PNG"


def test_rerun_reuses_every_stage(tiny_run):
    suite, out = tiny_run
    markers = sorted((out / "cases").rglob("stage.json"))
    before = {p: p.stat().st_mtime_ns for p in markers}
    results = run_suite(suite, out)
    assert {p: p.stat().st_mtime_ns for p in markers} == before
    assert not results["errors"] and set(results["cases"]["duck_table"]) == set(METHODS)


# our method alone on the tiny case: every kind of stage runs, at a fraction of the eight methods' cost
TINY_OURS = {**TINY, "name": "tiny_ours", "methods": ["ours"],
             "defaults": {k: v for k, v in TINY["defaults"].items() if k != "vrgs"}}


@pytest.fixture
def ray_cluster():
    """A one-CPU local Ray cluster owned by this test process; the runner's ``ray.init`` joins it."""
    import ray

    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_a_ray_run_gives_the_metrics_of_a_local_run(tmp_path, ray_cluster):
    """Each run starts from nothing in its own folder, so the Ray task recomputes every stage. The stages are
    seeded, so every metric agrees to the bit; only the measured seconds differ."""
    suite = _write(tmp_path / "tiny_ours.json", TINY_OURS)
    local = run_suite(suite, tmp_path / "local")
    remote = run_suite(suite, tmp_path / "ray", ray_address="local")
    assert not local["errors"] and not remote["errors"]

    def untimed(results):
        case = results["cases"]["duck_table"]
        return {m: {k: v for k, v in values.items() if k != "seconds"} for m, values in case.items()}

    assert set(untimed(local)) == {"ours"} and untimed(remote) == untimed(local)


def test_cli_bad_suite_is_exit_code_2(tmp_path, capsys):
    path = _write(tmp_path / "bad.json", {"cases": [{"name": "a", "prepare": {"iters": 1}}]})
    assert main(["--quiet", "bench", "run", str(path), str(tmp_path / "out")]) == 2
    assert "iters" in capsys.readouterr().err
