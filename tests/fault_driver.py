"""A signal at a chosen moment of a ``dgs prepare`` or ``dgs simulate`` run, for tests/test_faults.py.

The moment is a training step, a simulated frame, or the k-th file the run replaces or removes once its
long work (training, simulating) is over (a folder tree removed counts once). :class:`Moments` counts
those changes in the test's own process;
``python tests/fault_driver.py RUNS_JSON`` imports dgs once and runs each run in a forked child that sends
itself the signal (SIGKILL: nothing more runs, as when the machine or the OOM killer stops it), then prints
the children's exit codes as JSON (-N: killed by signal N). An outside ``kill`` would land anywhere, most
often in the imports on a busy machine; forking saves each run the seconds the imports take.
"""
import json
import os
import shutil
import sys

from decoupled_gaussian.cli import main
from decoupled_gaussian.prepare import stage, train
from decoupled_gaussian.simulate import stage as simulate_stage


class Moments:
    """Sends ``signum`` to this process when the trainer reaches ``at_step``, the simulation ``at_frame``, or just
    before the ``at_change``-th change once the work is over (never with the defaults); :attr:`changes` lists the
    changed paths."""

    def __init__(self, signum: int = 0, at_step: int = -1, at_change: int = 0, at_frame: int = -1):
        self.signum, self.at_step, self.at_change, self.at_frame = signum, at_step, at_change, at_frame
        self.changes: list[str] = []
        self._worked = False
        self._inside = False

    def install(self, setattr_=setattr) -> "Moments":
        """Wrap the trainer's step, the simulation's frames, the stages' long calls and the file changes (with
        ``setattr_``, e.g. pytest's ``monkeypatch.setattr``)."""
        setattr_(train.Trainer, "train_step", self._stepping(train.Trainer.train_step))
        setattr_(simulate_stage.FrameRecorder, "__call__", self._framing(simulate_stage.FrameRecorder.__call__))
        setattr_(stage, "run_training", self._working(stage.run_training))
        setattr_(simulate_stage, "simulate_config", self._working(simulate_stage.simulate_config))
        for module, name in ((os, "replace"), (os, "unlink"), (shutil, "rmtree")):
            setattr_(module, name, self._changing(getattr(module, name)))
        return self

    def _stepping(self, step):
        def train_step(trainer):
            if trainer.step == self.at_step:
                os.kill(os.getpid(), self.signum)
            return step(trainer)
        return train_step

    def _framing(self, record):
        def on_frame(recorder, state):
            if state.index == self.at_frame:
                os.kill(os.getpid(), self.signum)
            return record(recorder, state)
        return on_frame

    def _working(self, run):
        def work(*args, **kw):
            out = run(*args, **kw)
            self._worked = True
            return out
        return work

    def _changing(self, change):
        def changing(path, *args, **kw):
            if not self._worked or self._inside:
                return change(path, *args, **kw)
            self.changes.append(str(path))
            if len(self.changes) == self.at_change:
                os.kill(os.getpid(), self.signum)
            self._inside = True  # a tree's own unlinks are part of its one change
            try:
                return change(path, *args, **kw)
            finally:
                self._inside = False
        return changing


def run_forked(argv: list[str], signum: int, at_step: int = -1, at_change: int = 0, at_frame: int = -1) -> int:
    """``dgs argv`` in a forked child with :class:`Moments` installed; its exit code (-N: killed by signal N)."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            Moments(signum, at_step, at_change, at_frame).install()
            code = main(argv)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


if __name__ == "__main__":
    runs = json.loads(sys.argv[1])
    print(json.dumps([run_forked(**run) for run in runs]))
