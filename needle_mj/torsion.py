"""The torsion chain in MuJoCo: per-link friction in, roll angles out.

`TorsionChain` owns one `MjModel`/`MjData` pair. Once per control period the caller sets
each link's Coulomb friction (→ `dof_frictionloss`, N·m) and viscous friction
(→ `dof_damping`, N·m·s/rad) from where the link currently is, then advances the chain
with a roll-rate command to the drive. Windup, the dead band on reversal and stick–slip
come out of MuJoCo's dry-friction constraints and the twist tendons; nothing imposes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from needle_mj import constants as C
from needle_mj.config import NeedleParams, NumericsParams
from needle_mj.model import collar_joint, grip_tendon


def stick_slip_frictionloss(kinetic_nm: np.ndarray, static_extra_nm: np.ndarray, qvel_rad_per_s: np.ndarray,
                            stick_velocity_rad_per_s: float) -> np.ndarray:
    """The substep's dry-friction level of every link (any leading axes): a link (nearly) at
    rest, |q̇| < stick velocity, resists with the static level kinetic + extra; one that
    slides with the kinetic level."""
    return kinetic_nm + (np.abs(qvel_rad_per_s) < stick_velocity_rad_per_s) * static_extra_nm


@dataclass(frozen=True)
class FrictionState:
    """The chain's friction for the coming period (all (N,), per link): the model's
    dof_frictionloss (N·m) and dof_damping (N·m·s/rad) on the roll DOFs, the kinetic level,
    the static extra of a sticking link, and the stick velocity (rad/s; inf until stick–slip
    is first set)."""

    frictionloss_nm: np.ndarray
    damping_nms: np.ndarray
    kinetic_nm: np.ndarray
    static_extra_nm: np.ndarray
    stick_velocity_rad_per_s: float


def grip_stiffness(held_coulomb_nm: np.ndarray, presliding_rad: float) -> np.ndarray:
    """The elastic tissue grip of every link (any leading axes), N·m/rad: the tissue holds the
    link's collar with F_i/φ_p, so that the grip carries the Coulomb limit F_i at the pre-sliding
    angle φ_p (`TissueFriction.presliding_rad`)."""
    return held_coulomb_nm / presliding_rad


@dataclass(frozen=True)
class GripState:
    """The elastic grip's part of the chain's friction (all (N,), per link): the collars'
    dof_frictionloss (N·m) and dof_damping (N·m·s/rad), their kinetic level, and the grip
    tendons' stiffness (N·m/rad) and damping (N·m·s/rad)."""

    frictionloss_nm: np.ndarray
    damping_nms: np.ndarray
    kinetic_nm: np.ndarray
    stiffness_nm_per_rad: np.ndarray
    damping_nms_per_rad: np.ndarray


class TorsionChain:
    """N roll DOFs coupled by twist tendons and driven at the base.

    Attributes are addressed by MJCF name once, at construction. Public addresses: `dofs`
    (the roll DOFs as one slice of qvel/dof arrays), `qadr` (their qpos addresses, base to
    tip), `tip_qadr`, `act_id`/`act_adr` (the drive's actuator id and activation address).
    With an elastic tissue grip (`model.build_spec(elastic_grip=True)`; `elastic_grip` True):
    `collar_dofs` (the collars' DOFs as one slice, after the roll DOFs), `collar_qadr` and
    `grip_tendons` (the grip tendons as one slice of the tendon arrays); None without.
    """

    def __init__(self, model: mujoco.MjModel, needle: NeedleParams, numerics: NumericsParams):
        self.model = model
        self.data = mujoco.MjData(model)
        self.needle = needle
        self.numerics = numerics
        n = needle.n_links
        self.n_links = n
        self.dof = np.array([model.joint(C.roll_joint(i)).dofadr[0] for i in range(1, n + 1)])
        self.qadr = np.array([model.joint(C.roll_joint(i)).qposadr[0] for i in range(1, n + 1)])
        # the roll DOFs are the model's only DOFs, in order: address them as one slice
        assert np.array_equal(self.dof, np.arange(self.dof[0], self.dof[0] + n)), "roll DOFs not contiguous"
        self.dofs = slice(int(self.dof[0]), int(self.dof[0]) + n)
        self.tip_qadr = int(self.qadr[-1])
        self._frictionloss = model.dof_frictionloss[self.dofs]  # views into the model
        self._damping = model.dof_damping[self.dofs]
        # elastic tissue grip: one collar per link after the links, tied by a grip tendon
        self.elastic_grip = collar_joint(1) in {model.joint(j).name for j in range(model.njnt)}
        self.collar_dofs = self.collar_qadr = self.grip_tendons = None
        if self.elastic_grip:
            cd = np.array([model.joint(collar_joint(i)).dofadr[0] for i in range(1, n + 1)])
            gt = np.array([model.tendon(grip_tendon(i)).id for i in range(1, n + 1)])
            assert np.array_equal(cd, np.arange(cd[0], cd[0] + n)), "collar DOFs not contiguous"
            assert np.array_equal(gt, np.arange(gt[0], gt[0] + n)), "grip tendons not contiguous"
            self.collar_dofs = slice(int(cd[0]), int(cd[0]) + n)
            self.collar_qadr = np.array([model.joint(collar_joint(i)).qposadr[0] for i in range(1, n + 1)])
            self.grip_tendons = slice(int(gt[0]), int(gt[0]) + n)
            self._held_frictionloss = model.dof_frictionloss[self.collar_dofs]  # views into the model
            self._held_damping = model.dof_damping[self.collar_dofs]
            self._grip_k = model.tendon_stiffness[self.grip_tendons]
            self._grip_d = model.tendon_damping[self.grip_tendons]
        self._held_kinetic = np.zeros(n)
        act = model.actuator(C.ROLL_DRIVE_ACTUATOR)
        self.act_id = int(act.id)
        self.act_adr = int(model.actuator_actadr[act.id])
        self._static_extra = np.zeros(n)
        self._kinetic = np.zeros(n)
        self._stick_velocity = np.inf

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self._frictionloss[:] = 0.0
        self._damping[:] = 0.0
        self._static_extra[:] = 0.0
        self._kinetic[:] = 0.0
        self._rigid_grip()

    def _rigid_grip(self) -> None:
        self._held_kinetic[:] = 0.0
        if self.elastic_grip:
            self._held_frictionloss[:] = 0.0
            self._held_damping[:] = 0.0
            self._grip_k[:] = 0.0
            self._grip_d[:] = 0.0

    @property
    def grip_state(self) -> GripState | None:
        if not self.elastic_grip:
            return None
        return GripState(self._held_frictionloss.copy(), self._held_damping.copy(), self._held_kinetic.copy(),
                         self._grip_k.copy(), self._grip_d.copy())

    @grip_state.setter
    def grip_state(self, s: GripState) -> None:
        self._held_frictionloss[:], self._held_damping[:], self._held_kinetic[:] = s.frictionloss_nm, s.damping_nms, s.kinetic_nm
        self._grip_k[:], self._grip_d[:] = s.stiffness_nm_per_rad, s.damping_nms_per_rad

    @property
    def friction_state(self) -> FrictionState:
        return FrictionState(self._frictionloss.copy(), self._damping.copy(), self._kinetic.copy(),
                             self._static_extra.copy(), self._stick_velocity)

    @friction_state.setter
    def friction_state(self, s: FrictionState) -> None:
        self._frictionloss[:], self._damping[:] = s.frictionloss_nm, s.damping_nms
        self._kinetic[:], self._static_extra[:] = s.kinetic_nm, s.static_extra_nm
        self._stick_velocity = s.stick_velocity_rad_per_s

    @property
    def alpha_rad(self) -> float:
        """Actuator roll α (rad): the drive's integrated roll command."""
        return float(self.data.act[self.act_adr])

    @property
    def rolls(self) -> np.ndarray:
        """Absolute link rolls q_i (rad), base to tip, shape (N,)."""
        return self.data.qpos[self.qadr]  # (fancy indexing: already a copy)

    @property
    def tip_roll(self) -> float:
        return float(self.data.qpos[self.tip_qadr])

    # ---------------------------------------------------------------- friction
    def set_friction(
        self,
        coulomb_nm: np.ndarray,
        viscous_nms: np.ndarray,
        static_extra_nm: np.ndarray | None = None,
        stick_velocity_rad_per_s: float = np.inf,
    ) -> None:
        """Per-link friction for the coming period.

        coulomb_nm: kinetic Coulomb torque per link (N·m), shape (N,).
        viscous_nms: viscous coefficient per link (N·m·s/rad), shape (N,).
        static_extra_nm: extra breakaway torque of a sticking link (static − kinetic), or None.
        """
        self._kinetic[:] = coulomb_nm
        self._damping[:] = viscous_nms
        # the kinetic level always; with stick–slip, advance() raises sticking links per substep
        self._frictionloss[:] = coulomb_nm
        self._rigid_grip()  # until set_grip() moves the tissue's share onto the collars
        if static_extra_nm is None:
            self._static_extra[:] = 0.0
        else:
            self._static_extra[:] = static_extra_nm
            self._stick_velocity = stick_velocity_rad_per_s

    def set_grip(self, held_coulomb_nm: np.ndarray, held_viscous_nms: np.ndarray, presliding_rad: float) -> None:
        """Move the tissue's share of each link's friction (set by `set_friction` in the same
        period, which this follows) onto the link's collar, held by a grip tendon of stiffness
        `grip_stiffness` (F_i/φ_p) with Kelvin–Voigt damping τ·k as on the twist tendons. The
        stick–slip static extra, a tissue property, then acts on the collars. The channel's
        share stays on the links. Needs a model built with elastic_grip=True."""
        if not self.elastic_grip:
            raise ValueError("set_grip needs a model built with elastic_grip=True")
        self._frictionloss[:] = self._kinetic - held_coulomb_nm
        self._kinetic[:] = self._frictionloss
        self._damping[:] = self._damping - held_viscous_nms
        self._held_kinetic[:] = held_coulomb_nm
        self._held_frictionloss[:] = held_coulomb_nm
        self._held_damping[:] = held_viscous_nms
        self._grip_k[:] = grip_stiffness(self._held_kinetic, presliding_rad)
        self._grip_d[:] = self.numerics.twist_damping_time_s * self._grip_k

    def apply_tip_torque(self, torque_nm: float) -> None:
        """External torque on the tip link about its axis (N·m), held until changed."""
        self.data.qfrc_applied[self.dof[-1]] = torque_nm

    # ---------------------------------------------------------------- stepping
    def advance(self, u_roll_rad_per_s: float, n_substeps: int) -> None:
        """Advance `n_substeps` MuJoCo steps with the drive commanded at u_roll (rad/s)."""
        self.data.ctrl[self.act_id] = u_roll_rad_per_s
        if not self._static_extra.any():
            mujoco.mj_step(self.model, self.data, nstep=n_substeps)
            return
        # stick–slip: a link that is (nearly) at rest resists with the static level; with the
        # elastic grip on, the tissue's friction and so its static extra sit on the collars
        if self.elastic_grip and self._held_kinetic.any():
            qvel, fl, kin = self.data.qvel[self.collar_dofs], self._held_frictionloss, self._held_kinetic
        else:
            qvel, fl, kin = self.data.qvel[self.dofs], self._frictionloss, self._kinetic
        for _ in range(n_substeps):
            fl[:] = stick_slip_frictionloss(kin, self._static_extra, qvel, self._stick_velocity)
            mujoco.mj_step(self.model, self.data)

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far, by name (empty when clean)."""
        out = {}
        for name, w in mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            count = int(self.data.warning[int(w)].number)
            if count:
                out[name] = count
        return out
