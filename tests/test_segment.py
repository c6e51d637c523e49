"""The segment stage end to end on the sphere-on-plane scene, whose per-Gaussian truth is known."""
import json
import math

import cv2
import numpy as np
import pytest
import torch

from decoupled_gaussian.cli import main
from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.images import load_images
from decoupled_gaussian.io.ply import read_ply
from decoupled_gaussian.segment.config import SegmentConfig
from decoupled_gaussian.segment.masks import ClickGrabCut, Sam2Video, SegmentInputs
from decoupled_gaussian.segment.select import Click
from decoupled_gaussian.segment.stage import segment
from synthetic_objects import click_on_object, object_scene

ITERS = "40"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return object_scene(tmp_path_factory.mktemp("segment"))


def _gt_masks(scene):
    return [cv2.imread(str(c.mask_path), cv2.IMREAD_UNCHANGED) > 0 for c in scene.cameras]


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def _precision_recall(selected: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    tp = float((selected & truth).sum())
    return tp / max(float(selected.sum()), 1.0), tp / float(truth.sum())


def test_cli_with_masks_selects_the_sphere_and_its_support(scene):
    x, y = click_on_object(scene.cameras[1])
    rc = main(["--quiet", "segment", str(scene.workspace), "--masks", str(scene.dataset / "masks"),
               "--click", f"1:{x:.1f},{y:.1f}", "--iterations", ITERS])
    assert rc == 0
    out = scene.workspace / "segment"
    obj, rest = read_ply(out / "object.ply"), read_ply(out / "scene.ply")
    full = read_ply(out / "features.ply")
    assert len(obj) + len(rest) == len(full) == len(scene.cloud)
    assert full.extras["affinity"].shape == (len(full), 32) and obj.extras["affinity"].shape[1] == 32
    # Which Gaussians were picked: match the written object centres back to the truth cloud.
    index = {tuple(p): i for i, p in enumerate(scene.cloud.means.numpy().round(5).tolist())}
    picked = torch.zeros(len(scene.cloud), dtype=torch.bool)
    picked[[index[tuple(p)] for p in obj.means.numpy().round(5).tolist()]] = True
    precision, recall = _precision_recall(picked, scene.labels.bool())
    # The plane Gaussians hidden under the sphere's contact are invisible in every view, so
    # no 2D label can tell them apart; they cost a few points of precision.
    assert precision > 0.93 and recall > 0.95
    masks = [cv2.imread(str(out / "masks" / f"{c.name}.png"), cv2.IMREAD_UNCHANGED) > 0 for c in scene.cameras]
    assert np.mean([_iou(m, g) for m, g in zip(masks, _gt_masks(scene))]) > 0.9
    assert cv2.imread(str(out / "contact_sheet.png")).shape == (2 * 64, 4 * 64, 3)
    support = json.loads((out / "support.json").read_text())
    assert math.degrees(math.acos(abs(support["plane"]["normal"][2]))) < 1.0
    assert support["gravity"][2] < -0.999 and support["gravity_source"] == "plane"
    assert abs(support["plane"]["offset"]) < 0.01
    bbox = np.array([support["object_bbox"]["min"], support["object_bbox"]["max"]])
    assert np.abs(bbox.mean(0) - [0.1, -0.1, 0.22]).max() < 0.03
    report = json.loads((scene.workspace / "report.json").read_text())["stages"][-1]
    assert report["stage"] == "segment" and report["config"]["feature_iterations"] == int(ITERS)
    assert report["metrics"]["object_gaussians"] == len(obj)


def test_click_grabcut_masks_match_the_truth_without_any_mask(scene):
    cfg = SegmentConfig()
    x, y = click_on_object(scene.cameras[2])
    out = scene.workspace / "clicktest"
    source = ClickGrabCut([Click(2, x, y)], out_dir=out)
    maps = source.label_maps(SegmentInputs(scene.cloud, scene.cameras, load_images(scene.cameras), cfg))
    ious = [_iou(m > 0, g) for m, g in zip(maps, _gt_masks(scene))]
    assert min(ious) > 0.8 and np.mean(ious) > 0.88
    written = [cv2.imread(str(out / f"{c.name}.png"), cv2.IMREAD_UNCHANGED) for c in scene.cameras]
    assert all(np.array_equal(w > 0, m > 0) for w, m in zip(written, maps))


def test_stage_from_one_click_alone(scene):
    x, y = click_on_object(scene.cameras[0])
    cfg = SegmentConfig(feature_iterations=int(ITERS))
    result = segment(scene.workspace, ClickGrabCut([Click(0, x, y)], out_dir=scene.workspace / "cm"), cfg,
                     [Click(0, x, y)])
    precision, recall = _precision_recall(result.selection.mask, scene.labels.bool())
    assert precision > 0.9 and recall > 0.9
    assert result.metrics["label_source"] == "click-grabcut"


def test_cli_user_errors_exit_2(scene, capsys):
    ws = str(scene.workspace)
    assert main(["segment", ws, "--click", "0:999,1"]) == 2
    assert "outside" in capsys.readouterr().err
    assert main(["segment", ws]) == 2
    assert "--masks" in capsys.readouterr().err
    assert main(["segment", ws, "--masks", str(scene.dataset / "masks"), "--up", "1,2"]) == 2
    assert "--up" in capsys.readouterr().err
    assert main(["segment", str(scene.dataset), "--click", "0:1,1"]) == 2  # not a workspace


def test_sam2_without_the_package_or_file_names_them(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_sam2(name, *args, **kwargs):
        if name.startswith("sam2"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(builtins, "__import__", no_sam2)
        with pytest.raises(UserError, match=r"w\.pt: file not found; .*'sam2' package"):
            Sam2Video(tmp_path / "w.pt", "cfg", [Click(0, 1, 1)]).build()


def test_sam2_tiny_random_model_runs_the_protocol(scene):
    """A randomly initialised SAM2 (no weights exist here) must still give one map per view of the right size."""
    pytest.importorskip("sam2")
    x, y = click_on_object(scene.cameras[0])
    source = Sam2Video(None, "configs/sam2.1/sam2.1_hiera_t.yaml", [Click(0, x, y)])
    cams = scene.cameras[:3]
    maps = source.label_maps(SegmentInputs(scene.cloud, cams, load_images(cams), SegmentConfig()))
    assert len(maps) == 3 and all(m.shape == (c.height, c.width) for m, c in zip(maps, cams))
    assert all(set(np.unique(m)) <= {0, 1} for m in maps)


def test_click_on_the_background_class_is_a_user_error(scene, capsys):
    x, y = click_on_object(scene.cameras[1], centre=[-0.6, 0.6, 0.0])  # on the checker plane
    rc = main(["segment", str(scene.workspace), "--masks", str(scene.dataset / "masks"),
               "--click", f"1:{x:.1f},{y:.1f}", "--iterations", "20"])
    assert rc == 2 and "background class" in capsys.readouterr().err


def test_empty_click_masks_say_how_to_click(scene, capsys, monkeypatch):
    from decoupled_gaussian.segment.masks import ClickGrabCut

    monkeypatch.setattr(ClickGrabCut, "label_maps", lambda self, inputs: [np.zeros((c.height, c.width), np.int64)
                                                                          for c in inputs.cameras])
    assert main(["segment", str(scene.workspace), "--click", "0:5,5", "--iterations", "1"]) == 2
    assert "click masks are empty" in capsys.readouterr().err


def test_a_failed_support_check_writes_nothing(scene, tmp_path, capsys):
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(scene.workspace, ws, ignore=shutil.ignore_patterns("segment"))
    cfg = tmp_path / "seg.json"
    cfg.write_text(json.dumps({"max_contact_gap": 0.0, "feature_iterations": 5}))
    x, y = click_on_object(scene.cameras[1])
    assert main(["--quiet", "segment", str(ws), "--masks", str(scene.dataset / "masks"),
                 "--click", f"1:{x:.1f},{y:.1f}", "--config", str(cfg)]) == 2
    assert "does not touch the plane" in capsys.readouterr().err
    assert not (ws / "segment" / "object.ply").exists() and not (ws / "segment" / "support.json").exists()


def test_contact_sheet_resizes_tiles_into_rows_and_leaves_the_inputs_unlabelled(tmp_path):
    from decoupled_gaussian.io.images import write_contact_sheet

    small, large = np.full((8, 10, 3), 200, np.uint8), np.full((40, 50, 3), 100, np.uint8)
    tiles = [small, large, small.copy(), large.copy(), small.copy()]
    write_contact_sheet(tmp_path / "sheet.png", tiles, [str(i) for i in range(5)], columns=3, tile_size=(20, 16))
    sheet = cv2.cvtColor(cv2.imread(str(tmp_path / "sheet.png")), cv2.COLOR_BGR2RGB)
    assert sheet.shape == (2 * 16, 3 * 20, 3)
    assert (sheet[16:, 40:] == 0).all()  # the sixth cell has no tile
    assert (sheet[-1, :20] == 100).all() and (sheet[-1, 20:40] == 200).all()  # below the labels: tiles 3 and 4
    assert (small == 200).all() and (large == 100).all()
