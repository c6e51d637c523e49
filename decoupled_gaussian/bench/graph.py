"""A benchmark case as data: its stages, what each runs after, and what each stage's cache key is made of.

The runner walks :data:`STAGES` in order. A stage's folder holds its outputs
and ``stage.json``; it reruns only when its key changes. The key holds:

- ``after``: the keys of the stages it runs after, so a change upstream reruns
  it and everything downstream. It reads its inputs from their folders, in
  the order named, and from the case's views and ground truth
  (``runner.CaseData``, loaded once the segment stage has run).
- ``config``: the config it reads, as whole suite sections (``"eval"``) or
  single fields (``"decouple.seed"``).
- ``inputs``: the run-time values it reads. ``method`` is the method's name.
  ``label`` is the object's label in the scene's masks (from the segment
  stage's result). ``lpips`` and ``fid`` are the SHA-256 of the LPIPS and
  the FID network's file (None when that metric is off).
- ``code``: a hash of the source the stage runs, so a code change reruns it
  and a code fix never reuses a stale result. That source is every ``.py``
  file under the packages and modules the stage names in ``code`` (paths
  relative to ``decoupled_gaussian/``), plus :data:`CORE`. A stage names
  its own package and the modules outside it that it calls into (all but
  :data:`UNHASHED`); one that runs only a part of another stage's package
  (the baselines, the GT object: of restore) names those modules and what
  they import, so the rest of that package can change without rerunning it.
  ``bench/runner.py`` is named only by the stages whose work is done in it
  (evaluation, the GT object, the drop), not by those it only hands a
  folder to.

A stage with ``{method}`` in its name runs once per method of the case that
``each`` picks:

- ``"ablation"``: ours and its ablations;
- ``"baseline"``: the baselines;
- ``"method"``: all of them;
- ``"dropped"``: the methods whose restore stage wrote an object, which the
  drop test lets fall.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent
"""The ``decoupled_gaussian`` package folder, which the ``code`` paths are relative to."""

CORE = ("cameras.py", "configs.py", "devices.py", "gaussians.py", "runtime.py", "sh.py", "warp_interop.py",
        "workspace.py", "io", "render")
"""The code that every stage runs through: the Gaussian and camera types, the SH basis, the configs, the
workspace and the file formats (``io``), the rasterizer (``render``), the optimiser (``runtime``) and the
device hand-overs (``devices``)."""

UNHASHED = ("errors.py", "log.py", "timing.py")
"""Modules the stages import that cannot change a result (the error type, messages, step timers): in no key, so
rewording a message reuses the cache. ``tests/test_bench_graph.py`` checks that a stage's code names every other
module its packages import."""

PREPARE = ("prepare", "normals.py", "densify_ops.py")
"""Preparation: its package, the normal voting and the densification ops."""
RESTORE = ("restore", "normals.py", "densify_ops.py")
"""Our restoration: its package, the normal voting and the pruning op (the mask folders are read by ``io``)."""
BASELINE = ("bench/baselines.py", "simulate/filling.py", "restore/config.py", "restore/inpaint.py",
            "restore/scene_texture.py", "restore/texture.py", "densify_ops.py")
"""The baselines: theirs, PhysGaussian's filling, and the parts of restore they share with ours (the configs, the
inpainter, the scene texture fit and its parameters): a change in the rest of restore (decouple, footprint,
Poisson, proxy, the stage) reruns ours and its ablations, not them."""
GT_OBJECT = ("bench/runner.py", "restore/config.py", "restore/mesh2gaussians.py", "restore/remesh.py",
             "restore/object.py", "restore/texture.py", "densify_ops.py")
"""The GT object's fit, in the runner: the mesh as Gaussians and our object texture step (carving)."""
EVAL = ("bench/runner.py", "bench/metrics.py", "bench/lpips.py", "bench/fid.py", "restore/inpaint.py")
"""The evaluation steps: in the runner, on the metrics, the LPIPS and FID networks and restore's mask dilation."""


@dataclass(frozen=True)
class Stage:
    """One cached stage of a case (module doc)."""

    name: str
    """Its name in the timings; the part before the first ``/`` names the step that the runner runs."""
    after: tuple[str, ...] = ()
    config: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    code: tuple[str, ...] = ()
    each: str = ""
    """Empty for a stage run once; else which methods it runs for (module doc)."""
    folder: str = ""
    """Its folder in the case's folder, when that is not its name."""
    method: str | None = None
    """The method of one run of a per-method stage (see :meth:`for_method`)."""

    @property
    def step(self) -> str:
        return self.name.split("/")[0]

    @property
    def path(self) -> str:
        return self.folder or self.name

    def for_method(self, method: str) -> Stage:
        """This per-method stage's run for ``method``: ``{method}`` filled in."""
        def fill(names: tuple[str, ...]) -> tuple[str, ...]:
            return tuple(n.format(method=method) for n in names)

        return dataclasses.replace(self, name=self.name.format(method=method), after=fill(self.after),
                                   config=fill(self.config), folder=self.folder.format(method=method), method=method)

    def key(self, upstream_keys: dict[str, str], config: dict[str, dict], inputs: dict[str, object]) -> dict:
        """The cache key of this stage: the keys of the stages it runs after (from ``upstream_keys``, by name),
        the config fields it reads (from ``config``, every section as a dict), its inputs (from ``inputs``, by
        name) and its code's hash."""
        def value_of(name: str):
            section, _, attribute = name.partition(".")
            return config[section][attribute] if attribute else config[section]

        return {"after": {name: upstream_keys[name] for name in self.after},
                "config": {name: value_of(name) for name in self.config},
                "inputs": {name: inputs[name] for name in self.inputs},
                "code": code_digest(self.code)}


_DROP = ("simulate", "support.py", "bench/runner.py", "bench/metrics.py", "bench/fid.py")

STAGES: tuple[Stage, ...] = (
    Stage("scene", config=("scene",), code=("synthetic",)),
    Stage("prepare", after=("scene",), config=("prepare",), code=PREPARE),
    Stage("segment", after=("scene", "prepare"), config=("segment",), code=("segment", "support.py")),
    Stage("restore/{method}", each="ablation", after=("segment",), config=("decouple",), inputs=("method",),
          code=RESTORE, folder="methods/{method}"),
    Stage("restore/{method}", each="baseline", after=("segment",), config=("{method}", "decouple.seed"),
          inputs=("method",), code=BASELINE, folder="methods/{method}"),
    Stage("eval/{method}", each="method", after=("restore/{method}",), config=("eval",), inputs=("lpips", "fid"),
          code=EVAL),
    Stage("gt_object", after=("scene",), config=("gt_object", "decouple.seed"), inputs=("label",), code=GT_OBJECT),
    Stage("eval/gt_object", after=("gt_object",), config=("eval",), inputs=("lpips", "fid"), code=EVAL),
    Stage("drop/{method}", each="dropped", after=("restore/{method}", "restore/ours"), config=("drop",), code=_DROP),
    Stage("drop/gt_object", after=("gt_object", "restore/ours"), config=("drop",), code=_DROP),
    Stage("interaction/{method}", each="dropped", after=("drop/{method}", "drop/gt_object"),
          inputs=("lpips", "fid"), code=("bench/runner.py", "bench/metrics.py", "bench/lpips.py", "bench/fid.py")),
)
"""Every stage of a case, in the order the runner walks them (each after the stages it names)."""


@functools.lru_cache(maxsize=None)
def code_digest(paths: tuple[str, ...]) -> str:
    """The SHA-256 of the source of ``paths`` and :data:`CORE`: every ``.py`` file under each, by its path.

    Computed once per process: the source does not change while a benchmark runs.
    """
    files = set()
    for name in CORE + paths:
        path = PACKAGE / name
        if not path.exists():
            raise FileNotFoundError(f"bench/graph.py: a stage's code names {name}, which is not in {PACKAGE}")
        files.update(path.rglob("*.py") if path.is_dir() else [path])
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(f.relative_to(PACKAGE).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]
