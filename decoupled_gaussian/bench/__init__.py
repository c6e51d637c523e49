"""The decoupling benchmark (paper §5.3, Table 3), run on scenes from :mod:`decoupled_gaussian.synthetic`."""
