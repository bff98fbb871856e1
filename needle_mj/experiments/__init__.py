"""The experiment layer: the only place that knows the simulation core, the estimators and
the controller together. It is split by job:

- `pipeline`: the paper's pipeline (the closed-loop runner and its run specification,
  generate, evaluate, reproduce, figures, the open-loop demo);
- `realdata`: real recordings (import, the split by insertion, replay, calibrate, the
  learning curve);
- `rl`: the steering environment and its Gymnasium wrapper;
- `benchmark`: the versioned estimator benchmark.

Layering: needle_mj core <- estimation, control <- needle_mj.experiments <- needle_mj.cli.
Nothing in the core imports this package.
"""
