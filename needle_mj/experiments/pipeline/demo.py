"""Open-loop steering-like insertions and their lag statistics (`needle-mj demo`).

The demo, the physics tests and the benchmarks exercise the needle without an estimator,
a controller or a target (the closed loop is `needle_mj.experiments.pipeline.runner`): a
*steering-like* profile stands in for sliding-mode steering. It inserts at λ1 = 5 mm/s
while rolling at λ2 = 2π rad/s and reverses the roll at seeded random intervals of
0.3–0.9 s, about 20 reversals per 60 mm insertion, as real sliding-mode steering runs show
(docs/design.md "Calibration anchors").
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from needle_mj import constants as C
from needle_mj.io import Writer
from needle_mj.seeding import stream
from needle_mj.simulator import Observation, Simulator


def steering_profile(
    rng: np.random.Generator,
    n_steps: int,
    roll_speed_rad_per_s: float = C.ROLL_SPEED_RAD_PER_S,
    reversal_interval_s: tuple[float, float] = (0.3, 0.9),
) -> np.ndarray:
    """Roll-rate commands (n_steps,) rad/s: ±λ2 with reversals at random intervals."""
    u = np.empty(n_steps)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    t_next = rng.uniform(*reversal_interval_s)
    for k in range(n_steps):
        t = k * C.CONTROL_PERIOD_S
        if t >= t_next:
            sign = -sign
            t_next = t + rng.uniform(*reversal_interval_s)
        u[k] = sign * roll_speed_rad_per_s
    return u


@dataclass(frozen=True)
class LagStats:
    """|θ − α| over the samples of one or more insertions (rad)."""

    mean_rad: float
    p95_rad: float
    max_rad: float
    reversals_per_insertion: float
    n_samples: int

    @classmethod
    def of(cls, lag_rad: np.ndarray, reversals_per_insertion: float) -> "LagStats":
        a = np.abs(np.asarray(lag_rad))
        return cls(float(a.mean()), float(np.percentile(a, 95)), float(a.max()), reversals_per_insertion, a.size)


def run_open_loop(
    sim: Simulator,
    seed: int | np.random.SeedSequence,
    depth_m: float = 0.060,
    on_step=None,
) -> list[Observation]:
    """One steering-like insertion to `depth_m`. `on_step(sim, obs)` is called each period."""
    n = int(round(depth_m / (C.INSERTION_SPEED_M_PER_S * C.CONTROL_PERIOD_S)))
    u_roll = steering_profile(stream(seed, "profile"), n)
    obs = [sim.reset(seed)]
    if on_step:
        on_step(sim, obs[0])
    for k in range(n):
        obs.append(sim.step(C.INSERTION_SPEED_M_PER_S, u_roll[k]))
        if on_step:
            on_step(sim, obs[-1])
    return obs


def lag_statistics(sim: Simulator, seeds: list[int], depth_m: float = 0.060) -> LagStats:
    lags, reversals = [], []
    for seed in seeds:
        obs = run_open_loop(sim, seed, depth_m)
        lags.append([o.roll_rad - o.alpha_rad for o in obs])
        u = np.array([o.u_roll_rad_per_s for o in obs[1:]])
        reversals.append(int(np.sum(np.sign(u[1:]) != np.sign(u[:-1]))))
    return LagStats.of(np.concatenate(lags), float(np.mean(reversals)))


_RECORDING = re.compile(r"demo_[A-Za-z0-9_.\-]+_seed\d+\.rrd")


def recording_name(preset_name: str, seed: int) -> str:
    """demo_<preset>_seed<S>.rrd, the preset's name made a plain file name."""
    return f"demo_{re.sub(r'[^A-Za-z0-9_.-]', '_', preset_name)}_seed{seed}.rrd"


def _legacy_demo_names(d: Path) -> set[str] | None:
    """A demo directory written before ownership records: rerun recordings under demo's names only."""
    names = set()
    for p in d.iterdir():
        if not (_RECORDING.fullmatch(p.name) and p.is_file() and not p.is_symlink()):
            return None
        with p.open("rb") as fh:
            if fh.read(4) != b"RRF2":
                return None
        names.add(p.name)
    return names or None


DEMO_WRITER = Writer("demo", "a demo directory (rerun recordings)", may_write=lambda n: bool(_RECORDING.fullmatch(n)),
                     legacy=_legacy_demo_names)
"""What `demo --out DIR` writes (needle_mj.io.owned_file): its recordings, one per preset and seed."""


def record_demo(sim: Simulator, seed: int, path: Path, depth_m: float = 0.060) -> list[Observation]:
    """Run one insertion and write it to a rerun recording at `path` (atomically)."""
    from needle_mj.viz import BufferedRecording, RerunSink, close_recording

    rec = BufferedRecording(f"demo-{sim.preset.name}-{seed}", RerunSink.blueprint())
    sink = RerunSink(rec.stream)
    lengths = sim.link_lengths_m
    first = [True]

    def log(s: Simulator, o: Observation) -> None:
        if first[0]:
            sink.log_scene(s)
            first[0] = False
        pos, rot = s.link_poses()
        sink.log_step(o, pos, rot, lengths)

    obs = run_open_loop(sim, seed, depth_m, on_step=log)
    close_recording(rec, path, timeout_sec=30.0)
    return obs
