"""Paired closed-loop evaluation of roll estimators (`needle-mj evaluate`).

    spec = EvaluateSpec.create("gelatin", seed=1, n_trials=30,
                               estimators=("lstm", "ekf", "rigid", "oracle"), model_dir="runs/model")
    report = evaluate(spec, "runs/eval-gelatin")          # results.json, figures, .rrd
    report.results["summary"]["lstm"]["targeting_error_m"]["mean"]

Start state. Trials start as real insertions do: with the preset's `[randomize]` table each
trial draws its pre-wind, the coil's roll offset and setback, the actuator latency, a friction
scale and a sensor-noise scale from the "randomize" stream of its SeedSequence
(`RunSpec.draws`, as `generate --randomize`), the same for every estimator of the trial;
`randomize=False` (`--no-randomize`) runs every trial with the preset's own values.

Paired trials. Trial k runs with the SeedSequence `child(seed, k)` (needle_mj.seeding). From
it come the trial's target ("targets" stream), its CT-to-tracker registration
("registration" stream, presets with [registration]) and, through `Simulator.reset`, the
tissue realization, the obstacles and every sensor-noise stream. Every estimator of the
trial runs its own closed loop from a simulator reset with that same SeedSequence and the
same commanded target, so the tissue, target and noise are identical for all of them and
the differences between their results come from the estimator alone. Trials are
independent: trial k's results do not depend on the number of trials or on which other
estimators ran.

Targets. As in the paper's data collection (and `needle_mj.experiments.pipeline.generate`; both
draw them with `RunSpec.target`): uniform in volume in the trumpet-shaped workspace (200 mm
arcs, 40–75 mm deep), rejected unless reachable by the preset's needle (curvature floor
mean − 2 spreads, after the worst-case alignment lead).

The lung scenario (presets with [registration]). The target is picked in a simulated CT
frame and mapped to the tracker frame through a registration estimated from noisy
fiducials (`needle_mj.registration.simulate_registration`, point-based least squares):
- the lesion's true tracker-frame location, `target_m`, is drawn as above (the paper chose
  reachable, collision-free targets on the segmentation), and its CT coordinates are
  p_ct = R_trueᵀ(target − t_true);
- the controller is given the *registered* target R_est·p_ct + t_est (`commanded_target_m`);
- `targeting_error_m` is the final tip's distance to the true target, so the registration
  error is part of it; `tracker_frame_error_m` is the tracker's final 5-DOF reading to the
  commanded target (the paper's lung measure, "in the EM tracker frame, not accounting for
  registration error"; in every tissue it is the paper's measure: the EM tracker's reading of
  the final tip, its coil setback and noise included); `tre_m` is the target registration error ‖commanded − true‖ and `fre_m` the
  fiducial registration error of the fit.
Obstacles (airways, vessels) come from the simulator, placed per reset from the trial's
"obstacles" stream and kept clear of the commanded target; `collisions` counts the distinct
obstacles any link touched during the run. No obstacle avoidance is attempted (the paper
neither).

Outputs in DIR (written to a temporary sibling, then published by `needle_mj.io.publishing`
under a lock, so DIR is either the previous complete evaluation or the new complete one; it
records its files in DIR/.needle-mj-owned.json, and a DIR holding anything else, such as
the model being evaluated or a user's file, is refused before any work):
- results.json (docs/design.md "Contract", plus extra keys);
- fig3_angular_error.png, fig4_targeting_error.png, fig6_roll_trial_NNN.png (the paper's
  Figs. 3, 4 and 6; Fig. 6 for the representative trial, see `representative_trial`);
- trial_NNN.rrd: one rerun recording per trial holding every estimator's run of that trial.
  One file per trial, not per trial × estimator, because the runs of a trial share their
  scene (tissue, obstacles, target): side by side on one timeline they show exactly the
  paired comparison, and the file carries its blueprint (written in code, TrialSink).

Recordings replay each run: the simulator is reset with the trial's seed and stepped with
the commands the closed loop issued, which reproduces the run (it is checked sample by
sample) and gives the link poses for display without touching the closed-loop runner.

Units: SI throughout (m, rad, s); figures and console output show mm and degrees.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import Field

from control.sliding_mode import SlidingModeConfig, SlidingModeController
from control.targets import Workspace
from estimation.base import Estimator
from needle_mj import __version__
from needle_mj import constants as C
from needle_mj.config import NeedleParams, NumericsParams, SensorParams, SetupParams, TissuePreset
from needle_mj.experiments.pipeline.runner import InsertionRecord, closest_approach_m, run_batch
from needle_mj.experiments.pipeline.runspec import DEFAULT_CURVATURE_MARGIN_SIGMAS, RunSpec
from needle_mj.geometry import angular_error
from needle_mj.io import Writer, atomic_path, prepare_publish, publishing
from needle_mj.registration import Registration, simulate_registration
from needle_mj.seeding import stream
from needle_mj.simulator import Simulator
from needle_mj.workers import WorkerDied, WorkerFailed, run_jobs
from needle_mj.world import World

RESULTS_SCHEMA = "needle-mj/results/1"
RESULTS_FILE = "results.json"
MAX_TRIALS = 10_000
ESTIMATORS_USING_MODEL = ("lstm", "ekf", "ekf-informed")
"""Estimators that read the model directory: the LSTM its weights, the EKF its tuned Q."""


class EvaluateError(ValueError):
    """An evaluation request that cannot be carried out; the message is one line."""


# ------------------------------------------------------------------------------ the request
PARAMS_ORDER = (
    "tissue", "seed", "n_trials", "estimators", "model_dir", "needle", "setup", "sensor", "numerics", "controller",
    "workspace", "curvature_margin_sigmas", "recordings", "record_3d_hz", "figures",
)
"""The order of results.json's `params` keys, as written before the shared fields moved to
`RunSpec` (whose fields now come first in the model), so results stay byte-identical."""


class EvaluateSpec(RunSpec):
    """Everything that determines an evaluation's results: the shared run fields (`RunSpec`)
    and the fields below. Build it with `create`.

    estimators: names registered in `estimation.registry`, run in this order in every trial.
    model_dir: the model directory for "lstm" (weights) and "ekf" (tuned Q in ekf.json; the
        module defaults without one). Its content hash, not its path, enters `fingerprint`.
    recordings: write one .rrd per trial. record_3d_hz: rate of the 3-D entities in them
        (needle links, trajectory, frames); the plots keep every 40 Hz sample.
    figures: write the PNG figures.
    """

    Error: ClassVar[type[ValueError]] = EvaluateError

    n_trials: Annotated[int, Field(ge=1, le=MAX_TRIALS)]
    estimators: Annotated[tuple[str, ...], Field(min_length=1)]
    model_dir: str | None = None
    recordings: bool = True
    record_3d_hz: Annotated[float, Field(gt=0, le=C.CONTROL_RATE_HZ, allow_inf_nan=False)] = 10.0
    figures: bool = True

    @classmethod
    def create(
        cls,
        tissue: str | Path | TissuePreset,
        seed: int,
        n_trials: int,
        estimators: Sequence[str] = ("lstm", "ekf", "rigid", "oracle"),
        model_dir: str | Path | None = None,
        *,
        needle: NeedleParams | None = None,
        setup: SetupParams | None = None,
        sensor: SensorParams | None = None,
        numerics: NumericsParams | None = None,
        controller: SlidingModeConfig | None = None,
        workspace: Workspace | None = None,
        curvature_margin_sigmas: float = DEFAULT_CURVATURE_MARGIN_SIGMAS,
        recordings: bool = True,
        record_3d_hz: float = 10.0,
        figures: bool = True,
        randomize: bool = True,
    ) -> "EvaluateSpec":
        """Resolve the defaults (`RunSpec.shared_fields`) and check the request: raises
        EvaluateError / ConfigError (one line) for an unknown or repeated estimator, a bad
        trial count or seed, a missing model for the LSTM, or a model directory this code
        cannot use (e.g. another feature definition). randomize: each trial draws its start state
        and the other per-insertion quantities from the preset's `[randomize]` table, as
        `generate --randomize` does (a preset without one runs every trial with its own values)."""
        from estimation.registry import check_names

        preset = cls.load_preset(tissue)
        seed = cls.checked_seed(seed)
        n_trials = cls.checked_count(n_trials, "trials", MAX_TRIALS)
        names = tuple(str(n).strip() for n in estimators)
        check_names(names, EvaluateError, "give at least one estimator, e.g. lstm,ekf,rigid,oracle (no empty names)")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise EvaluateError(f"estimator {dup[0]!r} is listed twice")
        if model_dir is not None:
            check_model_dir(model_dir)
        elif "lstm" in names:
            raise EvaluateError("the lstm estimator needs a trained model: pass --model MODEL (train one with `needle-mj train`)")
        ranges = preset.randomize if randomize else None
        preset = preset.model_copy(update={"randomize": None})  # the ranges live in the spec
        shared = cls.shared_fields(preset, seed, needle=needle, setup=setup, sensor=sensor, numerics=numerics,
                                   controller=controller, workspace=workspace,
                                   curvature_margin_sigmas=curvature_margin_sigmas)
        return cls(
            **shared,
            randomize=ranges,
            n_trials=n_trials,
            estimators=names,
            model_dir=None if model_dir is None else str(Path(model_dir)),
            recordings=recordings,
            record_3d_hz=record_3d_hz,
            figures=figures,
        ).checked_ranges()

    # ---------------------------------------------------------------- derived
    @property
    def kappa_nominal_per_m(self) -> float:
        """The tissue's mean curvature: the κ a better-informed EKF (`ekf-informed`) assumes."""
        return self.tissue.curvature.mean_per_m

    @property
    def kappa_calibrated_per_m(self) -> float:
        """The κ the paper's EKF assumes in every tissue: calibrated in gelatin, the lab's
        training medium (docs/closed-loop.md, "What the paper's EKF knew";
        `estimation.registry.calibrated_kappa_per_m`)."""
        from estimation.registry import calibrated_kappa_per_m

        return calibrated_kappa_per_m(self.model_dir)

    def estimator_world(self) -> World:
        """What the trials show their estimators (`needle_mj.world.World`): the spec's world
        (`RunSpec.world()`, without any trial's draws), the gelatin-calibrated κ, and whether
        trials start pre-wound by a draw."""
        return replace(self.world(), kappa_calibrated_per_m=self.kappa_calibrated_per_m,
                       prewind_unknown=self.randomize is not None and self.randomize.prewind_rad is not None)

    def params(self) -> dict[str, Any]:
        """The full parameters as JSON-ready data (SI units), keys in PARAMS_ORDER first."""
        dump = self.model_dump(mode="json", by_alias=True)
        d = {k: dump.pop(k) for k in PARAMS_ORDER if k in dump}
        d.update(dump)  # a field not (yet) in PARAMS_ORDER is still recorded, after them
        d["workspace"] = self.workspace_record()
        d["target_curvature_floor_per_m"] = self.curvature_floor_per_m
        d["alignment_lead_m"] = self.alignment_lead_m
        d["ekf_kappa_per_m"] = self.kappa_calibrated_per_m
        d["ekf_informed_kappa_per_m"] = self.kappa_nominal_per_m
        has_q = self.model_dir is not None and (Path(self.model_dir) / "ekf.json").is_file()
        d["ekf_q_source"] = "model directory ekf.json (tuned on its training split)" if has_q else "estimation.ekf module defaults"
        return d

    def fingerprint(self) -> str:
        """A hash of everything that determines the results: the parameters (without the
        model's path), the model's content and this package's version. `reproduce` reuses a
        finished evaluation only when its fingerprint matches."""
        p = self.params()
        p.pop("model_dir", None)
        h = hashlib.sha256(json.dumps(p, sort_keys=True).encode())
        h.update(__version__.encode())
        if self.model_dir is not None:
            h.update(model_hash(self.model_dir).encode())
        return h.hexdigest()


def check_model_dir(model_dir: str | Path) -> dict[str, Any]:
    """Validate a model directory for use here and return its config. The checks are those
    of `estimation.modeldir.load_model_dir` (files, no pickles, tensors), including that its
    feature definition (config.json `features`) is exactly the one the LSTM computes
    (`estimation.lstm.FEATURE_SPEC`): a model trained on other inputs is refused, with one
    line naming the differing key."""
    from estimation.modeldir import load_model_dir

    path = Path(model_dir)
    if not path.exists():
        raise EvaluateError(f"model directory not found: {path}")
    return load_model_dir(path).config  # ModelDirError (a ValueError) with one line


def model_hash(model_dir: str | Path) -> str:
    """SHA-256 over the files of a model directory that determine its estimates."""
    from estimation.modeldir import CONFIG_FILE, EKF_FILE, WEIGHTS_FILE

    h = hashlib.sha256()
    for name in (CONFIG_FILE, WEIGHTS_FILE, EKF_FILE):
        f = Path(model_dir) / name
        h.update(name.encode())
        h.update(f.read_bytes() if f.is_file() else b"<absent>")
    return h.hexdigest()


def build_estimators(spec: EvaluateSpec) -> dict[str, Estimator]:
    """One estimator per name, built once (the LSTM's weights are loaded once); trials use
    clones. What each is told comes from `estimation.registry.estimator_options` on the
    trials' world (`EvaluateSpec.estimator_world`): the paper's EKF (`ekf`) the gelatin-calibrated
    curvature, `ekf-informed` the tissue's own; both the tissue's 5-DOF sensor noise and their
    Q from the model's ekf.json when it has one (tuned on its training split), else the module
    defaults."""
    from estimation.registry import estimator_options, make_estimator

    world = spec.estimator_world()
    return {n: make_estimator(n, model_dir=spec.model_dir, **estimator_options(n, world)) for n in spec.estimators}


# ------------------------------------------------------------------------------ one trial
@dataclass(frozen=True)
class TrialSetup:
    """What is common to every estimator of trial `trial`. Insertion (= tracker) frame, m.

    target_m: where the target really is. commanded_target_m: what the controller is given
    (the registered CT target in the lung; `target_m` elsewhere). target_ct_m: the target in
    CT coordinates (None without registration)."""

    trial: int
    seed: np.random.SeedSequence
    target_m: np.ndarray
    commanded_target_m: np.ndarray
    target_ct_m: np.ndarray | None = None
    registration: Registration | None = None
    draws: Mapping[str, float | int] | None = None
    """The trial's randomized parameters (`RunSpec.draws`; None when not randomized)."""

    @property
    def tre_m(self) -> float | None:
        return None if self.registration is None else float(np.linalg.norm(self.commanded_target_m - self.target_m))


def trial_setup(spec: EvaluateSpec, trial: int) -> TrialSetup:
    """Trial `trial`'s seed, targets and registration (see the module docstring)."""
    if not 0 <= trial < spec.n_trials:
        raise IndexError(f"trial {trial} is outside 0–{spec.n_trials - 1}")
    ss = spec.insertion_seed(trial)
    true = spec.target(trial)
    draws = spec.draws(trial) if spec.randomize is not None else None
    if spec.tissue.registration is None:
        return TrialSetup(trial, ss, true, true.copy(), draws=draws)
    reg = simulate_registration(spec.tissue.registration, stream(ss, "registration"))
    p_ct = reg.R_true.T @ (true - reg.t_true_m)
    return TrialSetup(trial, ss, true, reg.to_tracker_est(p_ct), p_ct, reg, draws)


@dataclass(frozen=True)
class RunSeries:
    """Per-sample series of one estimator's run (n + 1 samples, reset included): t (s), the
    true roll θ and actuator roll α (rad, unwrapped), the estimate θ̃ (rad) and Ω (rad)."""

    t_s: np.ndarray
    theta_rad: np.ndarray
    alpha_rad: np.ndarray
    theta_est_rad: np.ndarray
    omega_rad: np.ndarray

    @classmethod
    def of(cls, record: InsertionRecord) -> "RunSeries":
        obs, est = record.observations, record.estimates
        R_true = np.array([o.tip_rotation for o in obs])
        R_est = np.array([e.rotation for e in est])
        return cls(
            t_s=np.array([o.t_s for o in obs]),
            theta_rad=np.array([o.roll_rad for o in obs]),
            alpha_rad=np.array([o.alpha_rad for o in obs]),
            theta_est_rad=np.array([e.theta_rad for e in est], dtype=float),
            omega_rad=angular_error(R_est, R_true),
        )


@dataclass(frozen=True)
class TrialOutcome:
    """Trial `setup.trial`: the closed-loop record of every estimator (in run order), the
    obstacles of the scene (lung) and the simulators that ran it (name → Simulator, holding
    the trial's drawn parameters; `record_trial` replays on them)."""

    setup: TrialSetup
    records: dict[str, InsertionRecord]
    obstacles: tuple = ()
    simulators: Mapping[str, Simulator] | None = None


def trial_simulators(spec: EvaluateSpec, trial: int, names: Sequence[str],
                     sims: Mapping[str, Simulator] | None = None) -> Mapping[str, Simulator]:
    """One simulator per estimator for trial `trial`: `sims` when given and the spec is not
    randomized (simulators are reusable: reset per trial), else new ones with the trial's
    drawn parameters (`RunSpec.simulator(trial)`), the same for every estimator."""
    if sims is not None and spec.randomize is None:
        return sims
    return {n: spec.simulator(trial) for n in names}


def run_trial(
    spec: EvaluateSpec,
    trial: int,
    estimators: Mapping[str, Estimator],
    sims: Mapping[str, Simulator] | None = None,
) -> TrialOutcome:
    """Run every estimator's closed loop in trial `trial`, in lockstep (one batch of
    len(estimators) insertions sharing the trial's seed and commanded target).

    estimators: name → a built estimator (cloned here, so it is not modified). sims: name →
    a simulator built from `spec` (reused between trials; reset here); made if None, and
    always made for a randomized spec (`trial_simulators`)."""
    setup = trial_setup(spec, trial)
    names = list(estimators)
    sims = trial_simulators(spec, trial, names, sims)
    n = len(names)
    records = run_batch(
        [sims[k] for k in names],
        [estimators[k].clone() for k in names],
        np.tile(setup.commanded_target_m, (n, 1)),
        [setup.seed] * n,
        SlidingModeController(spec.controller),
    )
    return TrialOutcome(setup, dict(zip(names, records)), tuple(sims[names[0]].obstacles), sims)


def trial_rows(outcome: TrialOutcome, recording: str | None = None) -> list[dict[str, Any]]:
    """The results rows of one trial, one per estimator (contract keys first)."""
    s = outcome.setup
    rows = []
    for name, rec in outcome.records.items():
        sm = rec.summary
        path = np.array([o.tip_position_m for o in rec.observations])
        hit = sorted({j for o in rec.observations for j in o.obstacle_contacts})
        row: dict[str, Any] = {
            "trial": s.trial,
            "estimator": name,
            "targeting_error_m": float(np.linalg.norm(sm.final_tip_position_m - s.target_m)),
            "mean_angular_error_rad": sm.mean_angular_error_rad,
            "collisions": int(sm.collisions),
            # the paper's measure: the tracker's own final reading of the tip (the coil, its
            # noise included) against the target as given in the tracker frame
            "tracker_frame_error_m": float(np.linalg.norm(rec.observations[-1].sensor5.position_m - s.commanded_target_m)),
            "closest_approach_m": closest_approach_m(path, s.target_m),
            # where the estimator believed the tip was at the end: the controller stops on the
            # target plane *as estimated*, so this error passes into the targeting error
            "final_position_estimate_error_m": float(np.linalg.norm(rec.estimates[-1].position_m - sm.final_tip_position_m)),
            "tre_m": s.tre_m,
            "fre_m": None if s.registration is None else s.registration.fre_m,
            "obstacles_hit": hit,
            "reversals": int(sm.reversals),
            "steps": int(sm.steps),
            "duration_s": sm.steps * C.CONTROL_PERIOD_S,
            "insert_len_m": sm.insert_len_m,
            "stop_reason": sm.stop_reason,
            "mean_abs_lag_rad": sm.mean_abs_lag_rad,
            "max_abs_lag_rad": sm.max_abs_lag_rad,
            "target_m": s.target_m.tolist(),
            "commanded_target_m": s.commanded_target_m.tolist(),
            "final_tip_position_m": sm.final_tip_position_m.tolist(),
            "final_sensed_position_m": rec.observations[-1].sensor5.position_m.tolist(),
        }
        if s.draws is not None:
            row["draws"] = dict(s.draws)
        if recording is not None:
            row["recording"] = recording
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ summary
def _stats(values: Sequence[float]) -> dict[str, float | None]:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return {"mean": None, "median": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}


def summarise(rows: Sequence[Mapping[str, Any]], names: Sequence[str],
              pooled_omega: Mapping[str, np.ndarray] | None = None) -> dict[str, dict[str, Any]]:
    """Per estimator: n_trials; targeting_error_m {mean, median, max} (to the true target);
    mean_angular_error_rad, the mean over trials of each trial's mean Ω (every trial weighs
    the same, whatever its length); collisions, the total over trials of the distinct
    obstacles touched. Extra keys: the same statistics of the tracker-frame error and of the
    closest approach, collision-free trial counts, reversals and lag, stop reasons and,
    given `pooled_omega` (name → Ω of every sample of every trial, rad), its mean and the
    fraction of samples with Ω > 90°."""
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        rs = [r for r in rows if r["estimator"] == name]
        om = [r["mean_angular_error_rad"] for r in rs if r["mean_angular_error_rad"] is not None]
        om = [x for x in om if math.isfinite(x)]
        stops: dict[str, int] = {}
        for r in rs:
            stops[r["stop_reason"]] = stops.get(r["stop_reason"], 0) + 1
        entry: dict[str, Any] = {
            "n_trials": len(rs),
            "targeting_error_m": _stats([r["targeting_error_m"] for r in rs]),
            "mean_angular_error_rad": float(np.mean(om)) if om else None,
            "collisions": int(sum(r["collisions"] for r in rs)),
            "tracker_frame_error_m": _stats([r["tracker_frame_error_m"] for r in rs]),
            "closest_approach_m": _stats([r["closest_approach_m"] for r in rs]),
            "final_position_estimate_error_m": _stats([r["final_position_estimate_error_m"] for r in rs]),
            "trials_with_collisions": int(sum(r["collisions"] > 0 for r in rs)),
            "collision_free_trials": int(sum(r["collisions"] == 0 for r in rs)),
            "reversals_per_trial": float(np.mean([r["reversals"] for r in rs])) if rs else None,
            "mean_abs_lag_rad": float(np.mean([r["mean_abs_lag_rad"] for r in rs])) if rs else None,
            "stop_reasons": stops,
        }
        free = [r for r in rs if r["collisions"] == 0]
        entry["collision_free_targeting_error_m"] = _stats([r["targeting_error_m"] for r in free])
        entry["collision_free_tracker_frame_error_m"] = _stats([r["tracker_frame_error_m"] for r in free])
        if pooled_omega is not None and name in pooled_omega and len(pooled_omega[name]):
            om_all = np.asarray(pooled_omega[name], dtype=float)
            entry["pooled_angular_error_rad"] = float(np.nanmean(om_all))
            # beyond 90° the estimated bending direction points away from the true one: the
            # sliding mode then rolls the needle the wrong way
            entry["fraction_omega_above_90deg"] = float(np.mean(om_all > math.pi / 2))
        out[name] = entry
    return out


def representative_trial(rows: Sequence[Mapping[str, Any]], name: str) -> int:
    """The trial whose targeting error for estimator `name` is nearest that estimator's
    median (ties: the lower trial): a typical run, neither the best nor the worst."""
    rs = sorted((r for r in rows if r["estimator"] == name), key=lambda r: r["trial"])
    if not rs:
        raise ValueError(f"no trials for estimator {name!r}")
    med = float(np.median([r["targeting_error_m"] for r in rs]))
    return min(rs, key=lambda r: (abs(r["targeting_error_m"] - med), r["trial"]))["trial"]


def _json_safe(obj: Any) -> Any:
    """Non-finite floats become null (JSON has no NaN); numpy scalars become Python ones."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj


# ------------------------------------------------------------------------------ recordings
def recording_name(trial: int) -> str:
    return f"trial_{trial:03d}.rrd"


def record_trial(path: str | Path, spec: EvaluateSpec, outcome: TrialOutcome, sim: Simulator) -> Path:
    """Write trial `outcome` to a rerun recording at `path` (atomically), all estimators'
    runs in one file (TrialSink). Each run is replayed on `sim` (reset with the trial's seed,
    stepped with the run's recorded, executed roll rates, so without the set-up's actuator
    latency) for the link poses; the replay must reproduce
    the recorded tip path (to 1 µm; it is bit-identical with the same simulator), else
    RuntimeError."""
    from needle_mj.viz import BufferedRecording, TrialSink, close_recording

    s = outcome.setup
    replay_setup = sim.setup.replaying_executed_rates()
    if replay_setup != sim.setup:  # the recorded u_roll is the rate the actuator executed
        sim = replace(World.of_simulator(sim), setup=replay_setup).simulator(sim.numerics)
    names = list(outcome.records)
    stride = max(1, int(round(C.CONTROL_RATE_HZ / spec.record_3d_hz)))
    lengths = sim.link_lengths_m
    labels: dict[int, str] = {}
    for name, rec in outcome.records.items():
        for j in sorted({j for o in rec.observations for j in o.obstacle_contacts}):
            labels[j] = (labels[j] + ", " if j in labels else f"obstacle {j} hit by ") + name
    path = Path(path)
    rec_id = f"evaluate-{spec.tissue.name}-seed{spec.seed}-trial{s.trial:03d}"
    buf = BufferedRecording(rec_id, TrialSink.blueprint(names))  # written whole at the end (viz)
    sink = TrialSink(buf.stream, names)
    first = True
    for name, record in outcome.records.items():
        sim.reset(s.seed, target=s.commanded_target_m)
        if first:
            sink.log_scene(sim, s.commanded_target_m, s.target_m, labels)
            first = False
        series = RunSeries.of(record)
        sink.log_series(name, series.t_s, series.theta_rad, series.theta_est_rad, series.alpha_rad, series.omega_rad)
        last = len(record.observations) - 1
        for k, o_rec in enumerate(record.observations):
            o = sim.observation if k == 0 else sim.step(o_rec.u_insert_m_per_s, o_rec.u_roll_rad_per_s)
            if not np.allclose(o.tip_position_m, o_rec.tip_position_m, rtol=0.0, atol=1e-6):
                raise RuntimeError(
                    f"replaying trial {s.trial} ({name}) for its recording diverged from the closed-loop run at "
                    f"sample {k}: the simulator did not reproduce its own rollout"
                )
            if k % stride == 0 or k == last:
                e = record.estimates[k]
                pos, rot = sim.link_poses()
                sink.log_step(name, o_rec, (e.position_m, e.rotation), pos, rot, lengths)
    close_recording(buf, path, timeout_sec=60.0)
    return path


# ------------------------------------------------------------------------------ the output dir
def is_evaluation_dir(path: str | Path) -> bool:
    """True if `path` holds an evaluation written by this module (its results.json carries
    our schema)."""
    f = Path(path) / RESULTS_FILE
    try:
        return json.loads(f.read_text()).get("schema_version") == RESULTS_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


def _evaluation_file(name: str) -> bool:
    return name == RESULTS_FILE or bool(_FIGURE_NAME.fullmatch(name) or _RECORDING_NAME.fullmatch(name))


_FIGURE_NAME = re.compile(r"fig\d_[A-Za-z0-9_]+\.png")
_RECORDING_NAME = re.compile(r"trial_\d{3,}\.rrd")


def _legacy_evaluation_names(d: Path) -> set[str] | None:
    """An evaluation written before ownership records: results.json and the figures and
    recordings it lists."""
    if not is_evaluation_dir(d):
        return None
    try:
        res = json.loads((d / RESULTS_FILE).read_text())
    except (OSError, ValueError):
        return None
    listed = [*(res.get("figures") or []), *(res.get("recordings") or [])]
    return {RESULTS_FILE, *(n for n in listed if isinstance(n, str))}


EVALUATION_WRITER = Writer("evaluate", "an evaluation (results.json)", may_write=_evaluation_file,
                           legacy=_legacy_evaluation_names)
"""What `evaluate` writes into DIR (needle_mj.io.Writer): only these files are ever
replaced or deleted."""


def check_out(out: str | Path) -> None:
    """Refuse, before any work, an --out that cannot be written (a file, under a file, not
    writable, a symbolic link) or that holds anything `evaluate` did not write, such as a
    model directory or a user's file (one line, OutputError). An earlier evaluation there
    is replaced, whole, once the new one is complete."""
    prepare_publish(out, EVALUATION_WRITER, clean=False)


# ------------------------------------------------------------------------------ running
ProgressFn = Callable[[int, int, Mapping[str, Any] | None], None]
"""on_progress(done, total, last): called with done = 0 at the start (last None) and after
each trial with the trial's rows keyed by estimator."""


@dataclass(frozen=True)
class EvaluationReport:
    """What `evaluate` wrote: the results object (as in results.json) and the paths."""

    out: Path
    results: dict[str, Any]
    figures: list[Path]
    recordings: list[Path]
    wall_s: float


_TRIAL_WORKER: dict[str, Any] = {}


def _trial_worker_init(spec: EvaluateSpec, tmp: Path) -> None:
    _TRIAL_WORKER.update(spec=spec, tmp=tmp, estimators=build_estimators(spec),
                         sims={n: spec.simulator() for n in spec.estimators})


def _trial_worker_run(k: int) -> tuple[int, list[dict[str, Any]], dict[str, RunSeries], str | None]:
    w = _TRIAL_WORKER
    return _one_trial(w["spec"], k, w["estimators"], w["sims"], w["tmp"])


def _one_trial(spec: EvaluateSpec, k: int, estimators: Mapping[str, Estimator], sims: dict[str, Simulator],
               tmp: Path) -> tuple[int, list[dict[str, Any]], dict[str, RunSeries], str | None]:
    """Trial k: its rows, its series per estimator, and its recording's name (written to tmp)."""
    outcome = run_trial(spec, k, estimators, sims)
    rrd = recording_name(k) if spec.recordings else None
    if rrd is not None:
        record_trial(tmp / rrd, spec, outcome, outcome.simulators[next(iter(estimators))])
    return k, trial_rows(outcome, rrd), {n: RunSeries.of(r) for n, r in outcome.records.items()}, rrd


def _run_trials(spec: EvaluateSpec, estimators: Mapping[str, Estimator], tmp: Path, workers: int,
                take: Callable[..., None]) -> None:
    """Every trial of `spec`, in this process with `estimators` (workers = 1) or on a worker
    pool, each worker with its own; `take(k, rows, series, recording)` is called here as each
    finishes."""
    if workers <= 1 or spec.n_trials == 1:
        sims = {n: spec.simulator() for n in spec.estimators}
        for k in range(spec.n_trials):
            take(*_one_trial(spec, k, estimators, sims, tmp))
        return
    try:
        run_jobs(_trial_worker_run, range(spec.n_trials), lambda k, result: take(*result), workers=workers,
                 initializer=_trial_worker_init, initargs=(spec, tmp), describe=lambda k: f"trial {k}")
    except (WorkerDied, WorkerFailed) as err:
        raise EvaluateError(f"{err}; nothing was written: rerun") from None


def evaluate(spec: EvaluateSpec, out: str | Path, *, on_progress: ProgressFn | None = None,
             workers: int = 1) -> EvaluationReport:
    """Run the paired trials of `spec` and write DIR = `out` (see the module docstring).

    workers: processes that run trials side by side (`needle_mj.workers`); every trial's
    result depends on the spec and its index only, so DIR is the same for any count.

    Raises EvaluateError (one line) for an unusable `out` before any work; on any failure
    or interrupt the temporary directory is removed and `out` is left as it was."""
    from needle_mj.experiments.pipeline import figures as figs

    t0 = time.perf_counter()
    out = Path(out)
    check_out(out)
    names = list(spec.estimators)
    estimators = build_estimators(spec)  # a bad model or estimator fails here, before anything is written
    # locked for the whole run; published only complete (needle_mj.io.publishing)
    with publishing(out, EVALUATION_WRITER) as tmp:
        done: dict[int, tuple[list[dict[str, Any]], dict[str, RunSeries], str | None]] = {}
        if on_progress:
            on_progress(0, spec.n_trials, None)

        def take(k: int, trial_r: list[dict[str, Any]], trial_s: dict[str, RunSeries], rrd: str | None) -> None:
            done[k] = (trial_r, trial_s, rrd)
            if on_progress:
                on_progress(len(done), spec.n_trials, {r["estimator"]: r for r in trial_r})

        _run_trials(spec, estimators, tmp, workers, take)
        rows = [r for k in sorted(done) for r in done[k][0]]
        series = {k: done[k][1] for k in sorted(done)}
        recordings = [out / done[k][2] for k in sorted(done) if done[k][2] is not None]

        pooled = {n: np.concatenate([series[k][n].omega_rad for k in series]) for n in names}
        summary = summarise(rows, names, pooled)
        rep = representative_trial(rows, names[0])
        figure_paths: list[Path] = []
        if spec.figures:
            figure_paths = _write_figures(spec, tmp, rows, series, pooled, rep, figs)
        results = {
            "schema_version": RESULTS_SCHEMA,
            "tissue": spec.tissue.name,
            "seed": spec.seed,
            "trials": rows,
            "summary": summary,
            "estimators": names,
            "n_trials": spec.n_trials,
            "registration": _registration_summary(spec, rows),
            "representative_trial": rep,
            "figures": [p.name for p in figure_paths],
            "recordings": [p.name for p in recordings],
            "model": None if spec.model_dir is None else {
                "path": str(Path(spec.model_dir).resolve()), "sha256": model_hash(spec.model_dir),
            },
            "fingerprint": spec.fingerprint(),
            "needle_mj_version": __version__,
            "units": {
                "targeting_error_m": "m, final true tip to the true target",
                "tracker_frame_error_m": "m, the tracker's final 5-DOF reading to the commanded (registered) target",
                "tre_m": "m", "fre_m": "m", "closest_approach_m": "m", "final_position_estimate_error_m": "m",
                "mean_angular_error_rad": "rad", "mean_abs_lag_rad": "rad", "duration_s": "s",
            },
            "params": spec.params(),
            "wall_s": time.perf_counter() - t0,
        }
        results = _json_safe(results)
        with atomic_path(tmp / RESULTS_FILE) as f:
            f.write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
    return EvaluationReport(
        out=out, results=results, figures=[out / p.name for p in figure_paths], recordings=recordings,
        wall_s=time.perf_counter() - t0,
    )


def _registration_summary(spec: EvaluateSpec, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    reg = spec.tissue.registration
    if reg is None:
        return None
    first = {}
    for r in rows:
        first.setdefault(r["trial"], r)
    return {
        "n_fiducials": reg.n_fiducials,
        "fiducial_noise_m": reg.fiducial_noise_m,
        "fiducial_spread_m": reg.fiducial_spread_m,
        "tre_m": _stats([r["tre_m"] for r in first.values()]),
        "fre_m": _stats([r["fre_m"] for r in first.values()]),
        "per_trial": [{"trial": t, "tre_m": r["tre_m"], "fre_m": r["fre_m"]} for t, r in sorted(first.items())],
    }


def _write_figures(spec, tmp: Path, rows, series, pooled, rep: int, figs) -> list[Path]:
    names = list(spec.estimators)
    tissue = spec.tissue.name
    n = spec.n_trials
    errors = {m: np.array([r["targeting_error_m"] for r in sorted(rows, key=lambda r: r["trial"]) if r["estimator"] == m]) for m in names}
    tre = None
    if spec.tissue.registration is not None:
        tre = np.array([r["tre_m"] for r in sorted(rows, key=lambda r: r["trial"]) if r["estimator"] == names[0]])
    paths = [
        figs.angular_error_histograms(pooled, f"{tissue}: per-step angular error Ω over {n} trial(s)", tmp / "fig3_angular_error.png"),
        figs.targeting_errors(
            errors, f"{tissue}: targeting error per trial ({n} paired trial(s))", tmp / "fig4_targeting_error.png",
            reference_m=tre, reference_label="registration TRE",
        ),
        figs.roll_timeseries(
            {m: series[rep][m] for m in names}, f"{tissue}, trial {rep}: roll θ, estimates θ̃, actuator α and Ω",
            tmp / f"fig6_roll_trial_{rep:03d}.png",
        ),
    ]
    return paths


__all__ = [
    "EvaluateError", "EvaluateSpec", "EvaluationReport", "RESULTS_FILE", "RESULTS_SCHEMA", "RunSeries", "TrialOutcome",
    "EVALUATION_WRITER", "TrialSetup", "build_estimators", "check_model_dir", "check_out", "evaluate", "is_evaluation_dir", "model_hash",
    "record_trial", "recording_name", "representative_trial", "run_trial", "summarise", "trial_rows", "trial_setup",
]
