"""The simulate stage: MLS-MPM in Warp on the restored object's Gaussians (paper §3.2, §4.3).

Import the modules themselves (``simulate.stage``, ``simulate.solver``, …): this file re-exports nothing, so that
a light module of the package does not load Warp and torch with it.
"""
