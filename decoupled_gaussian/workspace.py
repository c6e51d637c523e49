"""Workspace folders: atomic outputs and an append-only ``report.json``.

Every stage writes through :func:`~decoupled_gaussian.io.atomic.atomic_write`
(temp file in the same folder, then ``os.replace``), so a crash never leaves a
half-written file and a stage can be rerun alone.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .io.atomic import write_json


class Workspace:
    """A folder holding one scene's stage outputs and its ``report.json``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    @property
    def report_path(self) -> Path:
        return self.root / "report.json"

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def read_report(self) -> dict:
        if not self.report_path.exists():
            return {"stages": []}
        with open(self.report_path) as f:
            return json.load(f)

    def append_report(self, stage: str, config: dict, timings: dict, metrics: dict) -> None:
        """Record one stage run: its config, timings (s) and metrics, with a timestamp."""
        report = self.read_report()
        report["stages"].append(
            {
                "stage": stage,
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "config": config,
                "timings": timings,
                "metrics": metrics,
            }
        )
        write_json(self.report_path, report)
