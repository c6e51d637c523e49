"""Benchmark: synthetic decoupling scenes with ground truth (paper §5.3)."""
from .scenes import SceneConfig, make_scene

__all__ = ["SceneConfig", "make_scene"]
