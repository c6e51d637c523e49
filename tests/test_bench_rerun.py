"""What a benchmark rerun recomputes: after a code change in a module only our restoration runs, and with
``--rerun``. Each stage's ``stage.json`` is rewritten when, and only when, the stage runs again, so the set of
rewritten markers is the set of recomputed stage folders."""
import json
import shutil

import pytest

from decoupled_gaussian.bench import graph
from decoupled_gaussian.bench.runner import run_suite
from decoupled_gaussian.cli import main
from test_bench_runner import TINY

# ours, one ablation and one object baseline: every kind of stage, at a third of the eight methods' cost;
# one frame of each drop (its start and end) is all the interaction stage needs to run
METHODS = ["ours", "ours_no_unce", "physgaussian"]
SUITE = {**TINY, "name": "tiny_rerun", "methods": METHODS,
         "defaults": {**{k: v for k, v in TINY["defaults"].items() if k != "vrgs"},
                      "drop": {**TINY["defaults"]["drop"], "frame_num": 1}}}
# every drop falls onto our restored scene, so it and its interaction come after restore/ours
DROPS = {f"{kind}/{m}" for kind in ("drop", "interaction") for m in METHODS} | {"drop/gt_object"}


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """One run of the suite, its cache keyed on a copy of the package's source, which the tests may edit:
    the keys then see the edit (the code that runs is the checkout's), and no edit to the checkout by
    someone else during the tests changes them."""
    root = tmp_path_factory.mktemp("rerun")
    package = root / "src" / "decoupled_gaussian"
    shutil.copytree(graph.PACKAGE, package, ignore=shutil.ignore_patterns("__pycache__"))
    suite = root / "suite.json"
    suite.write_text(json.dumps(SUITE))
    out = root / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(graph, "PACKAGE", package)
        graph.code_digest.cache_clear()
        first = run_suite(suite, out)
        assert not first["errors"]
        yield suite, out, first, package
    graph.code_digest.cache_clear()


def markers(out):
    """``{stage folder: stage.json's bytes}`` of the one case."""
    case = out / "cases" / "duck_table"
    return {p.parent.relative_to(case).as_posix(): p.read_bytes() for p in case.rglob("stage.json")}


def rewritten(before: dict, after: dict) -> set[str]:
    assert set(before) == set(after)
    return {name for name in before if before[name] != after[name]}


def folders(stages: set[str]) -> set[str]:
    """The folders of stages by name (restore/M lives in methods/M)."""
    return {("methods/" + s.split("/", 1)[1]) if s.startswith("restore/") else s for s in stages}


def test_a_restore_module_edit_reruns_our_restores_their_evaluations_and_the_drops(suite_run):
    """A fix in restore/poisson.py, which only our restoration runs: the keys of restore/ours and
    restore/ours_no_unce change, so they, their evaluations and every drop (each falls onto our restored
    scene) rerun; the baseline's restore and evaluation, the GT object's fit and evaluation and the stages
    before restore are reused. The edit stays: the later tests find the cache current for it."""
    suite, out, first, package = suite_run
    before = markers(out)
    poisson = package / "restore" / "poisson.py"
    poisson.write_text(poisson.read_text() + "\n# a fix in the Poisson step\n")
    graph.code_digest.cache_clear()
    results = run_suite(suite, out)
    expected = {"restore/ours", "restore/ours_no_unce", "eval/ours", "eval/ours_no_unce"} | DROPS
    assert rewritten(before, markers(out)) == folders(expected)
    assert set(results["ran"]["duck_table"]) == expected
    assert not results["errors"]
    # the reused baseline keeps its restoration figures to the bit
    case, old = results["cases"]["duck_table"], first["cases"]["duck_table"]
    assert {k: v for k, v in case["physgaussian"].items() if k.startswith("object_")} == \
        {k: v for k, v in old["physgaussian"].items() if k.startswith("object_")}


@pytest.mark.parametrize("rerun, expected", [
    (("physgaussian",), {"restore/physgaussian", "eval/physgaussian", "drop/physgaussian",
                         "interaction/physgaussian"}),
    (("eval",), {"eval/ours", "eval/ours_no_unce", "eval/physgaussian", "eval/gt_object"}),
    (("drop/gt_object", "interaction/ours"), {"drop/gt_object"} | {f"interaction/{m}" for m in METHODS}),
])
def test_rerun_forces_the_named_stages_and_everything_after_them(suite_run, rerun, expected):
    suite, out, _, _ = suite_run
    before = markers(out)
    results = run_suite(suite, out, rerun=rerun)
    assert set(results["ran"]["duck_table"]) == expected
    assert rewritten(before, markers(out)) == folders(expected)


@pytest.mark.parametrize("rerun, words", [("restor", ["restor", "restore/ours"]), ("gic", ["gic", "does not run"]),
                                          ("eval/vrgs", ["vrgs"])])
def test_cli_rerun_of_an_unknown_name_is_one_line_exit_2(suite_run, capsys, rerun, words):
    suite, out, _, _ = suite_run
    before = markers(out)
    assert main(["--quiet", "bench", "run", str(suite), str(out), "--rerun", f"eval,{rerun}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and all(w in err for w in words), err
    assert markers(out) == before  # refused before anything ran
