"""The decouple (restore) stage: a closed, filled object and a hole-free scene after separation (paper §4.2).

``decouple.decouple`` works on typed values (object and scene clouds, cameras, images, object masks);
``stage.decouple_workspace`` reads a segmented workspace and writes ``restore/``; ``config.DecoupleConfig``
holds every threshold. This file re-exports nothing, so that reading the config (``dgs decouple --help``) does
not load torch, Open3D and the rasterizer.
"""
