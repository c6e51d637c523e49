"""The ``dgs`` subcommands' argparse wiring, one module per command group: the pipeline stages (prepare,
segment, restore, simulate), ``make-scene``, ``bench`` and ``view``. ``info``, ``demo`` and ``run`` stay in
``cli.py``.

They sit above the stage packages and ``presets`` rather than inside each
stage: ``--quality`` turns a preset into a stage's config, and the presets know
every stage's config, so a stage package that held its own command would import
the presets that import it. Each module imports at its top only what its help
needs (configs, choices); the work's modules load in its ``run``, so ``dgs --help`` stays fast.
"""
