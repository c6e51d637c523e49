"""``dgs run`` on a workspace it has run on before reuses a finished stage only when that stage's last run had the
settings this run sets: another click re-segments, another preset retrains, a code update that added a config
field or a stage that resolved a default does not."""
import json

from decoupled_gaussian.demo import StageTimer, made_with
from decoupled_gaussian.io.atomic import StagedFolder
from decoupled_gaussian.workspace import Workspace

SEGMENT = {"tau": 0.9, "plane_prior": True}
CLICKS = {"clicks": [[1, 242.0, 130.0]], "negative_clicks": []}


def segmented(tmp_path, config=SEGMENT, metrics=CLICKS) -> Workspace:
    ws = Workspace(tmp_path / "ws", writable=True)
    ws.record_stage("prepare", {"iterations": 4410, "background": [0.0, 0.0, 0.0], "densify": {"cap": 10}},
                    {}, {})
    ws.prepare.scene_ply.write_text("a scene")
    staged = StagedFolder(ws.segment.dir)
    (staged.path / "object.ply").write_text("an object")
    ws.publish_stage(staged, "segment", config, {}, metrics)
    return ws


def test_a_stage_counts_as_made_with_the_settings_its_record_holds(tmp_path):
    ws = segmented(tmp_path)
    assert made_with(ws, ("segment",), SEGMENT, CLICKS)
    assert not made_with(ws, ("segment",), SEGMENT, {**CLICKS, "clicks": [[1, 100.0, 130.0]]})  # another click
    assert not made_with(ws, ("segment",), {**SEGMENT, "tau": 0.8}, CLICKS)
    assert not made_with(ws, ("decouple",), {}, {})  # never run
    # what the run leaves to the stage (None) and what the record predates are no difference; a preset is
    assert made_with(ws, ("prepare",), {"iterations": 4410, "background": None, "densify": {"cap": 10, "new": 1}})
    assert not made_with(ws, ("prepare",), {"iterations": 1000, "background": None})
    assert not made_with(ws, ("prepare",), {"iterations": 4410, "densify": {"cap": 20}})
    # tuples and lists are the same JSON
    assert made_with(ws, ("segment",), SEGMENT, {"clicks": [(1, 242.0, 130.0)], "negative_clicks": ()})


def test_the_step_reruns_a_finished_stage_made_otherwise(tmp_path):
    ws = segmented(tmp_path)
    ran = []
    timer = StageTimer()
    timer.step("segment", ws.segment.object_ply, lambda: ran.append("same"), lambda: made_with(ws, ("segment",),
                                                                                               SEGMENT, CLICKS))
    assert ran == [] and timer.timings["segment"] == 0.0
    timer.step("segment", ws.segment.object_ply, lambda: ran.append("clicked elsewhere"),
               lambda: made_with(ws, ("segment",), SEGMENT, {**CLICKS, "clicks": [[2, 10.0, 10.0]]}))
    assert ran == ["clicked elsewhere"]
    timer.step("decouple", ws.restore.object_ply, lambda: ran.append("decouple"))  # not there: it runs
    assert ran[-1] == "decouple"
    StageTimer(force=True).step("segment", ws.segment.object_ply, lambda: ran.append("forced"), lambda: True)
    assert ran[-1] == "forced"
    assert json.loads(ws.segment.record.read_text())["metrics"] == CLICKS
