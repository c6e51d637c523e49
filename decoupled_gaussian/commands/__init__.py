"""The pipeline stages' ``dgs`` subcommands, one module per stage.

They sit above the stage packages and ``presets`` rather than inside each
stage: ``--quality`` turns a preset into a stage's config, and the presets know
every stage's config, so a stage package that held its own command would import
the presets that import it.
"""
