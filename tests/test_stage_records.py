"""A stage's record lives among its outputs and report.json is a view of the records (issue 19, reliability).

The records' arrival with their outputs under kills is tests/test_faults.py's; here: the report a reader gets when
report.json is missing, stale or from before records (a workspace of report.json alone), and a simulation's
record, which counts only while it is the run in the simulation.json beside it.
"""
import json
import shutil

import pytest
import torch

from decoupled_gaussian.errors import UserError
from decoupled_gaussian.io.atomic import StagedFolder
from decoupled_gaussian.workspace import STAGE_RECORD, Workspace, stage_entry


def publish(ws: Workspace, folder, stage: str, config: dict, metrics: dict):
    """A stage run's publication as segment and decouple make it: one output file, then the record with it."""
    staged = StagedFolder(folder)
    (staged.path / "object.ply").write_text(f"{stage} {config}")
    return ws.publish_stage(staged, stage, config, {"total_s": 1.5}, metrics)


def prepared(ws: Workspace, config: dict, metrics: dict) -> None:
    """A preparation as publish_prepared makes it: the record, then scene.ply (a stand-in) moved in."""
    ws.record_stage("prepare", config, {"total_s": 2.0}, metrics)
    ws.prepare.scene_ply.write_text(f"trained with {config}")


def simulated(ws: Workspace, frames: int, total_s: float) -> None:
    """simulation.json as a simulation leaves it in WORKSPACE/simulate."""
    ws.simulate.dir.mkdir(parents=True, exist_ok=True)
    ws.simulate.summary.write_text(json.dumps({"metrics": {"frames": frames}, "timings": {"total_s": total_s}}))


def simulation_record(ws: Workspace, config: dict, timings: dict, metrics: dict, folder=None) -> None:
    """A simulation's record.json as run() publishes it among its outputs, then report.json rewritten."""
    path = (ws.simulate.dir if folder is None else folder) / STAGE_RECORD
    path.write_text(json.dumps(stage_entry("simulate", config, timings, metrics)))
    ws.report_published(path)


def record(path) -> dict:
    return json.loads((path / STAGE_RECORD).read_text())


def test_records_go_with_their_outputs_and_report_json_is_rebuilt_from_them(tmp_path):
    ws = Workspace(tmp_path / "ws", writable=True)
    prepared(ws, {"background": [1.0, 1.0, 1.0]}, {"gaussians": 10})
    publish(ws, ws.segment.dir, "segment", {"seed": 0}, {"label_source": "masks"})
    publish(ws, ws.restore.dir, "decouple", {"dense": True}, {"object_gaussians": 4})
    simulated(ws, 3, 0.5)
    simulation_record(ws, {"frame_num": 2}, {"total_s": 0.5}, {"frames": 3})
    records = [json.loads(p.read_text()) for p in (ws.prepare.record, ws.segment.record, ws.restore.record,
                                                   ws.simulate.record)]
    assert [r["stage"] for r in records] == ["prepare", "segment", "decouple", "simulate"]
    assert set(records[1]) == {"stage", "time", "config", "timings", "metrics"}  # report.json's entries, as before
    assert records[1]["config"] == {"seed": 0} and records[1]["metrics"] == {"label_source": "masks"}
    assert json.loads(ws.report_path.read_text()) == {"stages": records} == ws.read_report()
    assert ws.stage_records() == records
    assert torch.equal(ws.background(), torch.ones(3))

    # a segment rerun removes what decouple and simulate made and their records; the history keeps their entries
    publish(ws, ws.segment.dir, "segment", {"seed": 1}, {"label_source": "click-grabcut"})
    assert not ws.restore.dir.exists() and not ws.simulate.dir.exists()
    again = record(ws.segment.dir)
    assert ws.stage_records() == [records[0], again]
    assert json.loads(ws.report_path.read_text())["stages"] == [*records, again] == ws.read_report()["stages"]


def test_the_report_reads_when_report_json_is_missing_stale_or_damaged(tmp_path):
    ws = Workspace(tmp_path / "ws", writable=True)
    prepared(ws, {"background": [0.0, 0.5, 0.0]}, {"gaussians": 10})
    publish(ws, ws.segment.dir, "segment", {"seed": 0}, {"label_source": "masks"})
    first = record(ws.segment.dir)
    publish(ws, ws.segment.dir, "segment", {"seed": 1}, {"label_source": "click-grabcut"})
    history = json.loads(ws.report_path.read_text())["stages"]
    assert [e["config"].get("seed") for e in history] == [None, 0, 1]

    # killed between the swap and report.json's rewrite: report.json still ends with the previous run
    ws.report_path.write_text(json.dumps({"stages": history[:2]}))
    segments = [e for e in Workspace(ws.root).read_report()["stages"] if e["stage"] == "segment"]
    assert segments == [first, record(ws.segment.dir)] and segments[-1]["config"] == {"seed": 1}
    # the next stage's publication writes the view: report.json then holds the run it lacked
    publish(ws, ws.restore.dir, "decouple", {"dense": False}, {})
    assert json.loads(ws.report_path.read_text())["stages"] == [*history, record(ws.restore.dir)]

    # without report.json: the records of the outputs that are there, in pipeline order
    ws.report_path.unlink()
    assert [e["stage"] for e in Workspace(ws.root).read_report()["stages"]] == ["prepare", "segment", "decouple"]
    assert torch.equal(Workspace(ws.root).background(), torch.tensor([0.0, 0.5, 0.0]))

    # killed after a new preparation's record, before its scene.ply: no record counts
    ws.prepare.scene_ply.unlink()
    ws.record_stage("prepare", {"background": [1.0, 0.0, 0.0]}, {}, {"gaussians": 12})
    ws.report_path.unlink()
    assert Workspace(ws.root).stage_records() == [record(ws.segment.dir), record(ws.restore.dir)]

    # a damaged record is named, before a stage works (Workspace() reads the report), as a damaged report.json is
    ws.segment.record.write_text('{"stage": 3}')
    with pytest.raises(UserError, match=f"{ws.segment.record}: stage"):
        Workspace(ws.root)


def test_a_workspace_from_before_records_reads_as_it_did(tmp_path):
    """report.json alone (the layout before records): its entries are the report, the background and the last
    segment config come from it, and the next stage adds its record after them."""
    ws = Workspace(tmp_path / "ws", writable=True)
    old = {"stages": [
        {"stage": "prepare", "time": "2025-01-01T00:00:00", "config": {"background": [1.0, 1.0, 1.0]},
         "timings": {"total_s": 3.0}, "metrics": {"gaussians": 10}},
        {"stage": "segment", "time": "2025-01-01T00:01:00", "config": {"seed": 7}, "timings": {},
         "metrics": {"label_source": "masks"}}]}
    ws.report_path.write_text(json.dumps(old))
    ws.segment.dir.mkdir()
    (ws.segment.dir / "object.ply").write_text("the old run's")
    assert Workspace(ws.root).read_report() == old and Workspace(ws.root).stage_records() == []
    assert torch.equal(Workspace(ws.root).background(), torch.ones(3))
    publish(ws, ws.restore.dir, "decouple", {"dense": True}, {})
    assert json.loads(ws.report_path.read_text()) == {"stages": [*old["stages"], record(ws.restore.dir)]}
    assert [e for e in ws.read_report()["stages"] if e["stage"] == "segment"][-1]["config"] == {"seed": 7}


def test_a_simulation_record_counts_only_beside_its_own_simulation(tmp_path):
    """A record beside another run's simulation.json (one written there by hand, or by an older version that
    wrote the record after the outputs) no longer counts."""
    ws = Workspace(tmp_path / "ws", writable=True)
    simulated(ws, 6, 0.75)
    simulation_record(ws, {"frame_num": 5}, {"total_s": 0.75}, {"frames": 6})
    six = record(ws.simulate.dir)
    assert ws.stage_records() == [six] and ws.simulate.describes(six)
    simulated(ws, 3, 0.5)  # another run's simulation.json beside the record
    assert ws.stage_records() == [] and not ws.simulate.describes(six)
    assert ws.read_report()["stages"] == [six]  # the history keeps the run
    simulation_record(ws, {"frame_num": 2}, {"total_s": 0.5}, {"frames": 3})
    assert ws.stage_records() == [record(ws.simulate.dir)] and ws.read_report()["stages"][-1]["config"] == \
        {"frame_num": 2}
    shutil.rmtree(ws.simulate.dir)
    assert ws.stage_records() == []

    # a simulation into another folder (--out) keeps its record there, and report.json its entry
    out = tmp_path / "elsewhere"
    out.mkdir()
    (out / "simulation.json").write_text(json.dumps({"metrics": {"frames": 2}, "timings": {"total_s": 0.25}}))
    simulation_record(ws, {"frame_num": 1}, {"total_s": 0.25}, {"frames": 2}, out)
    assert json.loads(ws.report_path.read_text())["stages"][-1] == record(out)


def test_a_metric_that_is_not_a_number_is_written_as_null_in_standard_json(tmp_path):
    """A record with a NaN metric (segment's feature loss after zero steps) must still parse as JSON outside
    Python: no NaN or Infinity tokens, the value null, and report.json alike."""
    ws = Workspace(tmp_path / "ws")
    prepared(ws, {"iterations": 0}, {"heldout_psnr": float("nan"), "best": float("inf"), "views": [1.5, float("-inf")]})

    def strict(text: str):
        return json.loads(text, parse_constant=lambda token: pytest.fail(f"non-standard JSON token {token}"))

    metrics = strict(ws.prepare.record.read_text())["metrics"]
    assert metrics == {"heldout_psnr": None, "best": None, "views": [1.5, None]}
    report = strict(ws.report_path.read_text())
    assert report["stages"][0]["metrics"]["views"] == [1.5, None]
