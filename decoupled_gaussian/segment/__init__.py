"""The segment stage (paper §4.1.2, §4.2 first paragraph): label maps → affinity features → click →
object O / scene S, and the support plane with gravity.

Import the modules themselves (``segment.stage``, ``segment.config``, …): this file re-exports nothing, so that
reading the light ones (the config, for ``dgs segment --help``) does not load torch and the rasterizer.
"""
