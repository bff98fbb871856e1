"""The sliding-mode needle-steering law of Rucker et al. (IEEE T-RO 29(5), 2013).

The controller acts on the *estimated* tip pose (p̃, R̃), so any estimator can sit in the
loop (docs/design.md "Estimators and control"). Per 40 Hz control period:

    e   = R̃ᵀ(p_target − p̃)                 target in the tip frame (m)
    σ   = atan2(e_x, −e_y)                  angle of the target's projection in the tip
                                            x–y plane, measured from the bending
                                            direction −y (rad, in (−π, π])
    u1  = λ1                                insertion speed (m/s)
    u_α = λ2·sign(σ)                        actuator roll rate (rad/s); with a boundary
          λ2·σ/ε   for |σ| ≤ ε              layer ε > 0 it is linear inside |σ| ≤ ε
    stop when e_z ≤ 0                       the target is no longer ahead of the tip

Frames and signs follow the Webster (2006) unicycle of docs/conventions.md: the tip curves toward its
−y axis, and rolling the tip by +φ about its z axis turns the tip-frame target by −φ, so
dσ/dt = −u2 and the law drives σ to 0, i.e. it keeps the target in the bending plane on the
side the needle curves to.

All functions are pure and broadcast over a leading batch dimension (many targets or many
insertions at once). Units: m, s, rad, 1/m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_serializer, model_validator

from needle_mj import constants as C
from needle_mj.config import without_fixed_rate

_PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
_NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class SlidingModeConfig(BaseModel):
    """Gains and options of the sliding-mode law. Defaults: the paper's (Emerson et al. 2020).

    insertion_speed_m_per_s: λ1, the constant insertion speed u1 (5 mm/s).
    roll_speed_rad_per_s: λ2, the magnitude of the actuator roll rate u_α (2π rad/s).
    boundary_layer_rad: ε. 0 gives the pure switching law u_α = λ2·sign(σ), as in the paper.
        A positive ε makes u_α = λ2·σ/ε for |σ| ≤ ε. In discrete time σ_{k+1} = σ_k − T·u_α,
        so ε = λ2·T (0.157 rad at the defaults) makes the layer dead-beat on a rigid needle,
        and ε < λ2·T still chatters across σ = 0.
    terminal_step: in continuous time the law stops exactly where e_z reaches 0. At 40 Hz the
        stop is only detected up to λ1·T (0.125 mm) past that plane. With this option the
        period in which 0 < e_z < λ1·T inserts only e_z (u1 = e_z/T) and the insertion ends
        after it, so the tip stops on the target's plane (as estimated). Off, u1 = λ1 always
        and the loop stops at the first sample with e_z ≤ 0.
    max_insertion_m: safety limit on the insertion length; the loop ends there whatever e_z.

    The controller runs once per control period, C.CONTROL_PERIOD_S (40 Hz): not a setting.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    insertion_speed_m_per_s: _PositiveFloat = C.INSERTION_SPEED_M_PER_S
    roll_speed_rad_per_s: _PositiveFloat = C.ROLL_SPEED_RAD_PER_S
    boundary_layer_rad: Annotated[float, Field(ge=0, le=math.pi, allow_inf_nan=False)] = 0.0
    terminal_step: bool = True
    max_insertion_m: _PositiveFloat = 0.15

    @model_validator(mode="before")
    @classmethod
    def _fixed_rate(cls, data: Any) -> Any:
        return without_fixed_rate(data, "the controller acts once per control period")

    @model_serializer(mode="wrap")
    def _dump(self, handler: Any) -> dict[str, Any]:
        # rate_hz where it was a field (after the speeds): manifests and results record the
        # controller's rate, byte for byte as before it became a constant
        out = handler(self)
        keys = list(out)
        cut = keys.index("roll_speed_rad_per_s") + 1 if "roll_speed_rad_per_s" in out else 0
        return {**{k: out[k] for k in keys[:cut]}, "rate_hz": C.CONTROL_RATE_HZ, **{k: out[k] for k in keys[cut:]}}

    @property
    def period_s(self) -> float:
        return C.CONTROL_PERIOD_S

    @property
    def alignment_lead_m(self) -> float:
        """Insertion (m) during the worst initial alignment: a roll of π at λ2 before the
        bending plane first contains the target. During it the tip runs nearly straight."""
        return self.insertion_speed_m_per_s * math.pi / self.roll_speed_rad_per_s

    def error_bound_m(self, kappa_per_m: float | np.ndarray) -> float | np.ndarray:
        """Rucker et al.'s bound on the closest approach to a reachable target (m)."""
        return rucker_error_bound_m(kappa_per_m, self.insertion_speed_m_per_s, self.roll_speed_rad_per_s)


# ------------------------------------------------------------------------------ the law
def tip_frame_error(target_m: np.ndarray, position_m: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """e = Rᵀ(p_target − p): the target in the tip frame.

    target_m (..., 3) and position_m (..., 3) in the insertion frame (m); rotation (..., 3, 3)
    maps tip-frame vectors to the insertion frame. Returns e (..., 3) in m.
    """
    d = np.asarray(target_m, dtype=float) - np.asarray(position_m, dtype=float)
    return np.einsum("...ji,...j->...i", np.asarray(rotation, dtype=float), d)


def sliding_variable(e: np.ndarray) -> np.ndarray:
    """σ = atan2(e_x, −e_y) (rad, in (−π, π]) of tip-frame errors e (..., 3) → (...).

    σ = 0 when the target lies on the tip's −y side (the bending direction); σ = +π/2 for a
    target on +x. σ is undefined on the tip axis (e_x = e_y = 0), where atan2 gives 0.
    """
    e = np.asarray(e, dtype=float)
    return np.arctan2(e[..., 0], -e[..., 1])


def roll_rate_command(
    sigma_rad: np.ndarray, roll_speed_rad_per_s: float = C.ROLL_SPEED_RAD_PER_S, boundary_layer_rad: float = 0.0
) -> np.ndarray:
    """u_α = λ2·sign(σ), or λ2·σ/ε inside a boundary layer |σ| ≤ ε (ε > 0). rad/s, shape of σ."""
    sigma = np.asarray(sigma_rad, dtype=float)
    u = roll_speed_rad_per_s * np.sign(sigma)
    if boundary_layer_rad > 0:
        u = np.where(np.abs(sigma) <= boundary_layer_rad, roll_speed_rad_per_s * sigma / boundary_layer_rad, u)
    return u


def required_curvature_per_m(e: np.ndarray) -> np.ndarray:
    """Curvature (1/m) of the circular arc that leaves the tip along its heading and passes
    through the tip-frame point e (..., 3) → (...): κ_req = 2r/(r² + e_z²), r = √(e_x²+e_y²).

    The torus condition of Rucker et al., (r − 1/κ)² + e_z² ≥ 1/κ², is κ ≥ κ_req (expand
    the square): the target is reachable by a needle of curvature κ iff κ_req ≤ κ.
    """
    e = np.asarray(e, dtype=float)
    r2 = e[..., 0] ** 2 + e[..., 1] ** 2
    d2 = r2 + e[..., 2] ** 2
    return np.where(d2 > 0, 2.0 * np.sqrt(r2) / np.where(d2 > 0, d2, 1.0), 0.0)


def outside_torus(e: np.ndarray, kappa_per_m: float | np.ndarray) -> np.ndarray:
    """Rucker et al.'s reachability: (√(e_x²+e_y²) − 1/κ)² + e_z² ≥ 1/κ², evaluated as
    κ·(r² + e_z²) ≥ 2r (the same inequality times κ, finite for any κ ≥ 0). Shape (...)."""
    e = np.asarray(e, dtype=float)
    r2 = e[..., 0] ** 2 + e[..., 1] ** 2
    return np.asarray(kappa_per_m) * (r2 + e[..., 2] ** 2) >= 2.0 * np.sqrt(r2)


def rucker_error_bound_m(
    kappa_per_m: float | np.ndarray,
    insertion_speed_m_per_s: float = C.INSERTION_SPEED_M_PER_S,
    roll_speed_rad_per_s: float = C.ROLL_SPEED_RAD_PER_S,
) -> float | np.ndarray:
    """Rucker et al.'s bound on the closest approach to a reachable target (m).

    With λ̄ = λ2/(κλ1) > 1 and q̄ = √(1+λ̄²):
        min κ‖e‖ ≤ λ̄/q̄³ + (4πλ̄³ + 2λ̄)/(q̄³(λ̄² − 1)).
    At the paper's gains and κ = 5 1/m (λ̄ ≈ 251) the bound is about 43 µm. It holds for the
    continuous-time law on a torsionally rigid needle.
    """
    kappa = np.asarray(kappa_per_m, dtype=float)
    lam = roll_speed_rad_per_s / (kappa * insertion_speed_m_per_s)
    if np.any(lam <= 1.0):
        raise ValueError("the Rucker bound needs λ2 > κ·λ1 (roll faster than the needle bends)")
    q3 = (1.0 + lam**2) ** 1.5
    bound = (lam / q3 + (4.0 * math.pi * lam**3 + 2.0 * lam) / (q3 * (lam**2 - 1.0))) / kappa
    return float(bound) if bound.ndim == 0 else bound


# ------------------------------------------------------------------------------ controller
@dataclass(frozen=True)
class Command:
    """The controller's output for a batch of n insertions (arrays of shape (n,)).

    u_insert_m_per_s, u_roll_rad_per_s: the commands for the coming period (0 where `stop`).
    stop: the target is no longer ahead (e_z ≤ 0), or the insertion limit is reached: do not
        step; the insertion is over.
    final: apply this command, then end the insertion (the terminal partial step).
    sigma_rad: σ; error_tip_m (n, 3): e, the target in the estimated tip frame.
    """

    u_insert_m_per_s: np.ndarray
    u_roll_rad_per_s: np.ndarray
    stop: np.ndarray
    final: np.ndarray
    sigma_rad: np.ndarray
    error_tip_m: np.ndarray


class SlidingModeController:
    """Rucker et al.'s sliding-mode law on an estimated tip pose. Stateless between calls."""

    def __init__(self, config: SlidingModeConfig | None = None):
        self.config = config or SlidingModeConfig()

    def command(
        self,
        position_m: np.ndarray,
        rotation: np.ndarray,
        target_m: np.ndarray,
        insert_len_m: np.ndarray | float = 0.0,
    ) -> Command:
        """Commands for n insertions from their estimated poses.

        position_m (n, 3) or (3,): p̃ in the insertion frame (m); rotation (n, 3, 3) or (3, 3):
        R̃, tip → insertion frame; target_m (n, 3) or (3,); insert_len_m (n,) or scalar: the
        insertion so far (encoder), for the safety limit. A single pose gives arrays of shape (1,).
        """
        cfg = self.config
        p = np.asarray(position_m, dtype=float).reshape(-1, 3)
        n = len(p)
        R = np.asarray(rotation, dtype=float).reshape(n, 3, 3)
        t = np.asarray(target_m, dtype=float)
        if t.shape != p.shape:
            t = np.broadcast_to(t, p.shape)
        ins = np.asarray(insert_len_m, dtype=float)
        if ins.shape != (n,):
            ins = np.broadcast_to(ins, (n,))
        e = tip_frame_error(t, p, R)
        sigma = sliding_variable(e)
        ez = e[:, 2]
        T = cfg.period_s
        lam1 = cfg.insertion_speed_m_per_s
        stop = (ez <= 0.0) | (ins >= cfg.max_insertion_m - 1e-12)
        if cfg.terminal_step:
            final = ~stop & (ez < lam1 * T)
            u1 = np.where(final, ez / T, lam1)
        else:
            final = np.zeros(n, dtype=bool)
            u1 = np.full(n, lam1)
        # never insert past the safety limit
        room = np.maximum(cfg.max_insertion_m - ins, 0.0) / T
        final |= ~stop & (u1 >= room)
        u1 = np.where(stop, 0.0, np.minimum(u1, room))
        ua = np.where(stop, 0.0, roll_rate_command(sigma, cfg.roll_speed_rad_per_s, cfg.boundary_layer_rad))
        return Command(u1, ua, stop, final, sigma, e)


__all__ = [
    "Command", "SlidingModeConfig", "SlidingModeController", "outside_torus", "required_curvature_per_m",
    "roll_rate_command", "rucker_error_bound_m", "sliding_variable", "tip_frame_error",
]
