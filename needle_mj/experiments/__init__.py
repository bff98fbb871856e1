"""The experiment layer: work that needs the simulation core together with the estimators
and controllers (real-data import, replay, calibration, benchmarks, environments).

Layering: needle_mj core <- estimation, control <- needle_mj.experiments <- CLI. Nothing in
the core imports this package.
"""
