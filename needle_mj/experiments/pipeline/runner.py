"""The closed loop: simulator → sensors → estimator → sliding-mode controller, at 40 Hz.

    sims = [Simulator("gelatin") for _ in range(4)]
    records = run_batch(sims, OracleEstimator(), targets, seeds)   # lockstep
    record = run_insertion(Simulator("gelatin"), OracleEstimator(), target, seed)

Each control period, for every insertion still running:
1. the sensors are read (the simulator's observation after the last period);
2. the estimator is updated with that measurement (the 5-DOF reading, α and the commands
   of the period that just ended; the 6-DOF reading too for estimators that need it);
3. the controller computes (u1, u_α) from the *estimated* pose p̃, R̃ and the target;
4. the simulator advances one period with those commands.

An insertion ends when the controller says stop (the target is no longer ahead, e_z ≤ 0,
by the estimate) or after its terminal partial step, or at the insertion limit.

Batches step in lockstep: one estimator batch update, one vectorised controller call and,
for simulators that share their parameters, one `BatchSimulator` step (MuJoCo in C across
the insertions, vectorised friction, kinematics and sensors) per period for all running
insertions. Per-insertion results do not depend on the batch they ran in: each insertion's
randomness comes only from its own seed, and the batched simulator is bit-identical to
stepping each Simulator (tests/needle_mj/test_batch.py, tests/needle_mj/experiments/pipeline/test_runner.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from control.sliding_mode import SlidingModeController, sliding_variable, tip_frame_error
from estimation.base import BatchEstimator, Estimate, Estimator, LoopBatch, Measurement
from needle_mj.batch import BatchSimulator
from needle_mj.geometry import angular_error
from needle_mj.simulator import Observation, Simulator

STOP_TARGET_PLANE = "target_plane"
"""The insertion ended because the target was no longer ahead (e_z ≤ 0, by the estimate)."""
STOP_INSERTION_LIMIT = "insertion_limit"
"""The insertion ended at the controller's `max_insertion_m` safety limit."""
STOP_ESTIMATE_NOT_FINITE = "estimate_not_finite"
"""The insertion was stopped because the estimator returned a non-finite pose (a diverged
filter, say); the other insertions of the batch go on."""


@dataclass(frozen=True)
class InsertionSummary:
    """What one closed-loop insertion achieved. SI units, insertion frame.

    targeting_error_m: ‖p_final − p_target‖ with the *true* final tip position (docs/design.md).
    closest_approach_m: the smallest distance from the target to the true tip path (the
        polyline through the 40 Hz samples), the quantity Rucker et al.'s bound is about.
    reversals: sign changes of the actuator roll command, counted over its nonzero values.
    steps: control periods stepped; insert_len_m: the final insertion length.
    stop_reason: STOP_TARGET_PLANE, STOP_INSERTION_LIMIT or STOP_ESTIMATE_NOT_FINITE.
    mean_angular_error_rad: mean Ω between the estimated and the true tip orientation.
    mean_abs_lag_rad, max_abs_lag_rad: |θ − α| over the samples (true tip roll vs actuator).
    collisions: distinct obstacles any link touched during the insertion (scenes with
        obstacles, e.g. lung; 0 elsewhere).
    """

    target_m: np.ndarray
    final_tip_position_m: np.ndarray
    targeting_error_m: float
    closest_approach_m: float
    reversals: int
    steps: int
    insert_len_m: float
    stop_reason: str
    mean_angular_error_rad: float
    mean_abs_lag_rad: float
    max_abs_lag_rad: float
    collisions: int


@dataclass(frozen=True)
class InsertionRecord:
    """One insertion: the n+1 observations (reset and n periods), the estimator's estimate
    at each of them, σ at each sample (rad, from the estimated pose), the summary, and the
    roll rate the controller commanded for the period ending at each sample (n+1, rad/s; 0 at
    the reset; the observations carry the rate the drive executed)."""

    observations: list[Observation]
    estimates: list[Estimate]
    sigma_rad: np.ndarray
    target_m: np.ndarray
    summary: InsertionSummary
    u_roll_command_rad_per_s: np.ndarray


def count_reversals(u_roll_rad_per_s: np.ndarray) -> int:
    """Sign changes of a roll-rate command sequence, ignoring zero commands (a pause between
    two rolls in the same direction is not a reversal)."""
    s = np.sign(np.asarray(u_roll_rad_per_s, dtype=float))
    s = s[s != 0]
    return int(np.count_nonzero(s[1:] != s[:-1]))


def closest_approach_m(path_m: np.ndarray, point_m: np.ndarray) -> float:
    """Distance from `point_m` (3,) to the polyline through `path_m` (n, 3), m."""
    path = np.asarray(path_m, dtype=float)
    q = np.asarray(point_m, dtype=float)
    if len(path) == 1:
        return float(np.linalg.norm(path[0] - q))
    a, b = path[:-1], path[1:]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + s[:, None] * ab - q, axis=1)))


def _as_batch(estimators, n: int) -> tuple[BatchEstimator, bool]:
    """A BatchEstimator for n insertions and whether it needs the 6-DOF reading."""
    if isinstance(estimators, Estimator):
        return LoopBatch([estimators.clone() for _ in range(n)]), estimators.needs_6dof
    if isinstance(estimators, BatchEstimator):
        members = getattr(estimators, "members", ())
        needs = bool(getattr(estimators, "needs_6dof", False)) or any(m.needs_6dof for m in members)
        return estimators, needs
    members = list(estimators)
    if len(members) != n or not all(isinstance(m, Estimator) for m in members):
        raise ValueError(f"need one Estimator per insertion ({n}), got {len(members)}")
    if len({id(m) for m in members}) != n:
        raise ValueError("each insertion needs its own Estimator instance (they carry state)")
    return LoopBatch(members), any(m.needs_6dof for m in members)


MIN_BATCH = 4
"""Fewest running insertions that `run_batch` steps through a `BatchSimulator`: its fixed
cost per period (a few hundred numpy calls) pays off only above this; fewer are stepped by
their own Simulators. The choice never changes a result (the two are bit-identical)."""


def run_batch(
    sims: Sequence[Simulator],
    estimators: Estimator | BatchEstimator | Sequence[Estimator],
    targets_m: np.ndarray,
    seeds: Sequence[int | np.random.SeedSequence],
    controller: SlidingModeController | None = None,
    *,
    threads: int = 1,
) -> list[InsertionRecord]:
    """Run n closed-loop insertions in lockstep and return one record per insertion.

    sims: n distinct simulators (each is reset here with its seed and target).
    estimators: one Estimator (cloned per insertion), a list of n Estimators, or a
        BatchEstimator for n insertions. A BatchEstimator keeps receiving the last
        measurement of an insertion that has ended (its output is then ignored), so that it
        is always updated with n measurements.
    targets_m: (n, 3) targets in the insertion frame (m). seeds: n seeds.
    controller: the sliding-mode controller (default gains if None).
    threads: MuJoCo threads across the insertions (`BatchSimulator`); results do not depend
        on it.

    When the simulators share their parameters and at least `MIN_BATCH` are running, they
    are stepped together by a `needle_mj.batch.BatchSimulator` (bit-identical to stepping
    each; the simulators hold the final state afterwards either way).
    """
    n = len(sims)
    targets = np.asarray(targets_m, dtype=float).reshape(n, 3)
    if len(seeds) != n:
        raise ValueError(f"need one seed per insertion ({n}), got {len(seeds)}")
    if len({id(s) for s in sims}) != n:
        raise ValueError("each insertion needs its own Simulator")
    ctl = controller or SlidingModeController()
    batch, with_6dof = _as_batch(estimators, n)
    loop_members = batch.members if isinstance(batch, LoopBatch) else None

    engine = BatchSimulator(sims, nthread=threads) if n >= MIN_BATCH and BatchSimulator.compatible(sims) else None
    try:
        if engine is not None:
            obs = [[o] for o in engine.reset(seeds, targets)]
        else:
            obs = [[sim.reset(seed, target=t)] for sim, seed, t in zip(sims, seeds, targets)]
        # the reset always carries the tracker's starting pose: an EKF started in the lab's frame
        # reads it there (estimation.ekf, "The start"); later periods only where an estimator needs it
        reset_m = [Measurement.from_observation(o[0], with_6dof=True) for o in obs]
        last_m = reset_m if with_6dof else [Measurement.from_observation(o[0]) for o in obs]
        est = [[e] for e in batch.reset(reset_m)]
        commands: list[list[float]] = [[0.0] for _ in range(n)]
        running = np.ones(n, dtype=bool)
        reason: list[str | None] = [None] * n

        while running.any():
            idx = np.flatnonzero(running)
            P = np.array([est[i][-1].position_m for i in idx], dtype=float)
            R = np.array([est[i][-1].rotation for i in idx], dtype=float)
            bad = ~(np.isfinite(P).all(axis=1) & np.isfinite(R).all(axis=(1, 2)))
            if bad.any():
                for i in idx[bad]:
                    running[i] = False
                    reason[i] = STOP_ESTIMATE_NOT_FINITE
                idx, P, R = idx[~bad], P[~bad], R[~bad]
                if not len(idx):
                    continue
            cmd = ctl.command(P, R, targets[idx], np.array([obs[i][-1].insert_len_m for i in idx]))
            go = np.flatnonzero(~cmd.stop)
            running[idx[cmd.stop]] = False
            ids = idx[go]
            if engine is not None and len(ids) < MIN_BATCH:
                engine.sync()  # the last few go on in their own Simulators, from the same state
                engine = None
            u1, u2 = cmd.u_insert_m_per_s[go], cmd.u_roll_rad_per_s[go]
            if engine is not None:
                new = engine.step(u1, u2, ids=ids)
            else:
                new = [sims[i].step(a, b) for i, a, b in zip(ids.tolist(), u1, u2)]
            stepped = ids.tolist()
            for i, o, c in zip(stepped, new, u2.tolist()):
                obs[i].append(o)
                commands[i].append(c)
                last_m[i] = Measurement.from_observation(o, with_6dof=with_6dof, u_roll_command=c)
            running[ids[cmd.final[go]]] = False
            if not stepped:
                continue
            if loop_members is not None:  # independent members: update only those that stepped
                for i in stepped:
                    est[i].append(loop_members[i].update(last_m[i]))
            else:
                new_est = batch.update(last_m)
                for i in stepped:
                    est[i].append(new_est[i])
    finally:
        if engine is not None:
            engine.sync()

    limit = ctl.config.max_insertion_m - 1e-9
    for i in range(n):
        if reason[i] is None:
            reason[i] = STOP_INSERTION_LIMIT if obs[i][-1].insert_len_m >= limit else STOP_TARGET_PLANE
    return [_record(obs[i], est[i], targets[i], reason[i], commands[i]) for i in range(n)]


def run_insertion(
    sim: Simulator,
    estimator: Estimator,
    target_m: np.ndarray,
    seed: int | np.random.SeedSequence,
    controller: SlidingModeController | None = None,
) -> InsertionRecord:
    """One closed-loop insertion (a batch of one). The estimator itself is used and left in
    its final state."""
    return run_batch([sim], [estimator], np.asarray(target_m, dtype=float)[None], [seed], controller)[0]


def _record(observations: list[Observation], estimates: list[Estimate], target: np.ndarray, stop_reason: str,
            commands: list[float]) -> InsertionRecord:
    tip = np.array([o.tip_position_m for o in observations])
    R_true = np.array([o.tip_rotation for o in observations])
    R_est = np.array([e.rotation for e in estimates])
    p_est = np.array([e.position_m for e in estimates])
    sigma = sliding_variable(tip_frame_error(target, p_est, R_est))
    lag = np.abs(np.array([o.roll_rad - o.alpha_rad for o in observations]))
    last = observations[-1]
    summary = InsertionSummary(
        target_m=target.copy(),
        final_tip_position_m=last.tip_position_m.copy(),
        targeting_error_m=float(np.linalg.norm(last.tip_position_m - target)),
        closest_approach_m=closest_approach_m(tip, target),
        reversals=count_reversals([o.u_roll_rad_per_s for o in observations[1:]]),
        steps=last.step,
        insert_len_m=last.insert_len_m,
        stop_reason=stop_reason,
        mean_angular_error_rad=float(np.mean(angular_error(R_est, R_true))),
        mean_abs_lag_rad=float(lag.mean()),
        max_abs_lag_rad=float(lag.max()),
        collisions=len({j for o in observations for j in o.obstacle_contacts}),
    )
    return InsertionRecord(observations, estimates, sigma, target.copy(), summary, np.array(commands, dtype=float))


__all__ = [
    "MIN_BATCH", "STOP_ESTIMATE_NOT_FINITE", "STOP_INSERTION_LIMIT", "STOP_TARGET_PLANE", "InsertionRecord", "InsertionSummary",
    "closest_approach_m", "count_reversals", "run_batch", "run_insertion",
]
