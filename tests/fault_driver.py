"""A signal at a chosen moment of a ``dgs`` run (prepare, segment, decouple, simulate), for tests/test_faults.py.

The moment is a training step, a simulated frame, the n-th call of a named function (a stage's inner work), or
the k-th file the run replaces or removes once its long work (training, simulating) is over or once it starts
publishing a staged folder (a folder tree removed counts once). :class:`Moments` counts those changes in the
test's own process; ``python tests/fault_driver.py RUNS_JSON`` imports dgs once and runs each run in a forked
child that sends itself the signal (SIGKILL: nothing more runs, as when the machine or the OOM killer stops it),
then prints the children's exit codes as JSON (-N: killed by signal N). An outside ``kill`` would land anywhere,
most often in the imports on a busy machine; forking saves each run the seconds the imports take. A run's
``output`` file takes what the child prints (its stdout and stderr, Warp's native messages included).

A run with ``branches`` forks once more when it starts publishing a staged folder (segment, decouple): each
branch is a process that carries on from there in the same workspace and is signalled before its ``at_change``-th
change; once it has died, its workspace is moved to the branch's ``keep`` folder and the one the run had at that
moment put back, and the run itself finishes uninterrupted. The kills at publication thus share one computation.
"""
import importlib
import json
import os
import shutil
import sys
import traceback
from pathlib import Path

from decoupled_gaussian.cli import main
from decoupled_gaussian.io import atomic
from decoupled_gaussian.prepare import stage, train
from decoupled_gaussian.simulate import stage as simulate_stage


class Moments:
    """Sends ``signum`` to this process when the trainer reaches ``at_step``, the simulation ``at_frame``, the
    ``at_call_n``-th call of ``at_call`` ("module:function") begins, or just before the ``at_change``-th change once
    the work is over (never with the defaults); :attr:`changes` lists the changed paths."""

    def __init__(self, signum: int = 0, at_step: int = -1, at_change: int = 0, at_frame: int = -1,
                 at_call: str = "", at_call_n: int = 1, branches: tuple[dict, ...] = (), workspace: str = "",
                 branch_codes: str = ""):
        self.signum, self.at_step, self.at_change, self.at_frame = signum, at_step, at_change, at_frame
        self.at_call, self.at_call_n = at_call, at_call_n
        self.branches, self.workspace, self.branch_codes = list(branches), workspace, branch_codes
        self.changes: list[str] = []
        self._worked = False
        self._inside = False
        self._calls = 0

    def install(self, setattr_=setattr) -> "Moments":
        """Wrap the trainer's step, the simulation's frames, the stages' long calls, ``at_call``, the publication of a
        staged folder and the file changes (with ``setattr_``, e.g. pytest's ``monkeypatch.setattr``)."""
        setattr_(train.Trainer, "train_step", self._stepping(train.Trainer.train_step))
        setattr_(simulate_stage.FrameRecorder, "__call__", self._framing(simulate_stage.FrameRecorder.__call__))
        setattr_(stage, "run_training", self._working(stage.run_training))
        setattr_(stage, "publish_prepared", self._publishing(stage.publish_prepared))
        setattr_(simulate_stage, "simulate_config", self._working(simulate_stage.simulate_config))
        setattr_(atomic.StagedFolder, "publish", self._publishing(atomic.StagedFolder.publish))
        if self.at_call:
            module, name = self.at_call.split(":")
            module = importlib.import_module(module)
            setattr_(module, name, self._calling(getattr(module, name)))
        for module, name in ((os, "replace"), (os, "unlink"), (shutil, "rmtree")):
            setattr_(module, name, self._changing(getattr(module, name)))
        return self

    def _signal(self) -> None:
        os.kill(os.getpid(), self.signum)

    def _stepping(self, step):
        def train_step(trainer):
            if trainer.step == self.at_step:
                self._signal()
            return step(trainer)
        return train_step

    def _framing(self, record):
        def on_frame(recorder, state):
            if state.index == self.at_frame:
                self._signal()
            return record(recorder, state)
        return on_frame

    def _calling(self, function):
        def call(*args, **kw):
            self._calls += 1
            if self._calls == self.at_call_n:
                self._signal()
            return function(*args, **kw)
        return call

    def _working(self, run):
        def work(*args, **kw):
            out = run(*args, **kw)
            self._worked = True
            return out
        return work

    def _publishing(self, publish):
        """segment's and decouple's work is over when they publish their staged folder, prepare's and import-ply's
        (which may train nothing: ``--flatten-iterations 0``) when they publish their scene."""
        def publishing(*args, **kw):
            self._worked = True
            if self.branches:
                self._branch()
            return publish(*args, **kw)
        return publishing

    def _branch(self) -> None:
        """Fork each branch (which returns here and publishes); in this process, keep what each left and put back the
        workspace as it was (see the module doc), then write the branches' exit codes to :attr:`branch_codes`."""
        root = Path(self.workspace)
        at_publish = root.with_name(f"{root.name}.at-publish")
        self._inside = True  # the moves and copies here are the driver's, not the run's changes
        try:
            shutil.copytree(root, at_publish, symlinks=True)
            codes = []
            for branch in self.branches:
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    self.branches, self._inside = [], False
                    self.signum, self.at_change = int(branch["signum"]), int(branch["at_change"])
                    print_to(branch["output"])
                    return
                _, status = os.waitpid(pid, 0)
                codes.append(os.waitstatus_to_exitcode(status))
                os.rename(root, branch["keep"])
                shutil.copytree(at_publish, root, symlinks=True)
            shutil.rmtree(at_publish)
            Path(self.branch_codes).write_text(json.dumps(codes))
        finally:
            self._inside = False

    def _changing(self, change):
        def changing(path, *args, **kw):
            if not self._worked or self._inside:
                return change(path, *args, **kw)
            self.changes.append(str(path))
            if len(self.changes) == self.at_change:
                self._signal()
            self._inside = True  # a tree's own unlinks are part of its one change
            try:
                return change(path, *args, **kw)
            finally:
                self._inside = False
        return changing


def print_to(path: str | None) -> None:
    """This process's stdout and stderr (file descriptors 1 and 2, as native code writes them) into ``path``."""
    if path is not None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)


def run_forked(argv: list[str], signum: int = 0, output: str | None = None, **moment) -> int:
    """``dgs argv`` in a forked child with :class:`Moments` (``moment``: its keywords) installed; its exit code
    (-N: killed by signal N). ``output``: a file that takes the child's stdout and stderr."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            print_to(output)
            Moments(signum, **moment).install()
            code = main(argv)
        except SystemExit as e:  # argparse
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # os._exit below would swallow it unprinted
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


# Imported by the runs' first calls, seconds each on a busy machine: imported once here, before the forks. Not
# Open3D itself: a child forked after its native module loaded hung in it (its Python dependencies are safe).
PRELOAD = ("decoupled_gaussian.segment.stage", "decoupled_gaussian.restore.stage", "torch._dynamo", "sklearn",
           "dash", "plotly.graph_objects", "yaml", "addict", "pydantic")

if __name__ == "__main__":
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    runs = json.loads(sys.argv[1])
    print(json.dumps([run_forked(**run) for run in runs]))
