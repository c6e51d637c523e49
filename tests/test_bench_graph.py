"""The benchmark's stage graph: every stage runs after stages declared before it, its code exists, and its cache
key changes with its upstream keys, its config, its inputs and its source."""
import ast

import pytest

from decoupled_gaussian.bench import graph
from decoupled_gaussian.bench.graph import CORE, STAGES, Stage, code_digest
from decoupled_gaussian.bench.runner import STEPS
from decoupled_gaussian.bench.schema import METHODS


def test_every_stage_runs_after_stages_walked_before_it_and_has_a_step():
    walked = set()
    for stage in STAGES:
        assert stage.step in STEPS, stage.name
        assert stage.each in ("", "ablation", "baseline", "method", "dropped"), stage.name
        runs = [stage.for_method(m) for m in METHODS] if stage.each else [stage]
        for run in runs:
            assert set(run.after) <= walked, (run.name, set(run.after) - walked)
            assert "{" not in run.name + run.path + "".join(run.after + run.config), run
        walked.update(run.name for run in runs)


def test_every_code_path_names_source_in_the_package():
    for name in set(CORE).union(*(stage.code for stage in STAGES)):
        path = graph.PACKAGE / name
        assert (path.is_dir() and any(path.rglob("*.py"))) or (path.suffix == ".py" and path.is_file()), name


def _imported_modules(path):
    """The package's module files that the file ``path`` imports, function-local imports included."""
    base = list(path.relative_to(graph.PACKAGE).parent.parts)
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            stem = base[:len(base) - node.level + 1] + (node.module.split(".") if node.module else [])
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "decoupled_gaussian":
            stem = node.module.split(".")[1:]
        elif isinstance(node, ast.Import):
            found.update(graph.PACKAGE.joinpath(*a.name.split(".")[1:]).with_suffix(".py") for a in node.names
                         if a.name.startswith("decoupled_gaussian."))
            continue
        else:
            continue
        for parts in [stem] + [stem + [a.name] for a in node.names]:
            if parts:
                found.update({graph.PACKAGE.joinpath(*parts).with_suffix(".py"),
                              graph.PACKAGE.joinpath(*parts, "__init__.py")})
    return {f for f in found if f.is_file()}


def _files(names):
    return {f for n in names for f in ((graph.PACKAGE / n).rglob("*.py") if (graph.PACKAGE / n).is_dir()
                                        else [graph.PACKAGE / n])}


def test_a_stage_code_names_every_module_its_packages_import():
    """Follow the imports of every package and module a stage's code names (but the runner, whose named file is
    only the steps run there, not all it imports): each module reached must be hashed, or a change in it would
    reuse a stale result. simulate/validation.py is not followed: the tests' and benchmarks' units scenes, no
    stage runs it."""
    not_followed = {graph.PACKAGE / "simulate" / "validation.py", graph.PACKAGE / "bench" / "runner.py"}
    for stage in STAGES:
        hashed = _files(CORE + stage.code + graph.UNHASHED)
        todo, seen = list(_files(stage.code) - not_followed), set()
        while todo:
            f = todo.pop()
            if f not in seen:
                seen.add(f)
                todo.extend(_imported_modules(f) - not_followed)
        assert seen <= hashed, (stage.name, sorted(str(f.relative_to(graph.PACKAGE)) for f in seen - hashed))


def test_our_restore_code_is_in_no_baseline_nor_the_gt_object():
    """A change in a module only our restoration runs (decouple, Poisson, proxy, footprint, the stage) reruns
    ours and its ablations, not the baselines nor the GT object's fit."""
    ours_only = {graph.PACKAGE / "restore" / f for f in ("decouple.py", "footprint.py", "poisson.py", "proxy.py",
                                                        "stage.py")}
    by_name = {s.name.split("/")[0] + (f"/{s.each}" if s.each else ""): s for s in STAGES}
    assert ours_only <= _files(by_name["restore/ablation"].code)
    for name in ("restore/baseline", "gt_object"):
        assert not ours_only & _files(by_name[name].code), name


@pytest.fixture
def package(tmp_path, monkeypatch):
    """A stand-in package holding CORE and two stage packages, for code_digest to hash."""
    for name in CORE:
        path = tmp_path / name
        (path.parent if path.suffix else path).mkdir(parents=True, exist_ok=True)
        (path if path.suffix else path / "mod.py").write_text(f"# {name}\n")
    for pkg in ("alpha", "beta"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "stage.py").write_text(f"# {pkg}\n")
    monkeypatch.setattr(graph, "PACKAGE", tmp_path)
    code_digest.cache_clear()
    yield tmp_path
    code_digest.cache_clear()


def test_a_stage_code_hash_changes_with_its_own_package_and_the_core_only(package):
    digest = code_digest.__wrapped__  # uncached: the source changes within the test
    before = digest(("alpha",))
    (package / "beta" / "stage.py").write_text("# beta, edited\n")
    assert digest(("alpha",)) == before  # another stage's package
    (package / "alpha" / "stage.py").write_text("# alpha, edited\n")
    edited = digest(("alpha",))
    assert edited != before
    (package / "io" / "mod.py").write_text("# io, edited\n")
    core_edited = digest(("alpha",))
    assert core_edited != edited
    (package / "alpha" / "notes.txt").write_text("not source")
    assert digest(("alpha",)) == core_edited
    with pytest.raises(FileNotFoundError, match="gamma"):
        digest(("gamma",))


def test_a_stage_key_holds_its_upstream_keys_config_fields_inputs_and_code(package):
    stage = Stage("eval/{method}", after=("restore/{method}",), config=("eval", "decouple.seed"),
                  inputs=("method",), code=("alpha",)).for_method("gic")
    assert (stage.name, stage.after, stage.method) == ("eval/gic", ("restore/gic",), "gic")
    config = {"eval": {"dilation": 21}, "decouple": {"seed": 3, "poisson_depth": 8}, "drop": {"height": 0.5}}
    key = stage.key({"restore/gic": "k1", "restore/ours": "k0"}, config, {"method": "gic", "label": 1})
    assert key == {"after": {"restore/gic": "k1"}, "config": {"eval": {"dilation": 21}, "decouple.seed": 3},
                   "inputs": {"method": "gic"}, "code": code_digest(("alpha",))}
