"""The decouple (restore) stage: a closed, filled object and a hole-free scene after separation (paper §4.2).

``decouple`` works on typed values (object and scene clouds, cameras, images,
object masks); ``decouple_workspace`` reads a segmented workspace and writes
``restore/``. ``DecoupleConfig`` holds every threshold.
"""
from .config import DecoupleConfig
from .decouple import DecoupleResult, decouple
from .stage import decouple_workspace

__all__ = ["DecoupleConfig", "DecoupleResult", "decouple", "decouple_workspace"]
