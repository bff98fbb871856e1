"""The experiment layer: the only place that knows the simulation core, the estimators and
the controller together: the closed-loop runner, dataset generation, evaluation, reproduce,
figures, the open-loop demo, real-data import, replay, calibration, benchmarks and
environments; and, in its `cli_*` modules, the command-line commands (the CLI layer).

Layering: needle_mj core <- estimation, control <- needle_mj.experiments <- CLI
(`needle_mj.cli` and the `cli_*` command modules). Nothing in the core imports this package.
"""
