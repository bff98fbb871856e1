"""Names and physical constants: the one place every number and MJCF name lives.

All values are SI. Each constant carries its source; where a number is a modelling
choice rather than a measurement, the docstring says so and why.
"""

from __future__ import annotations

import math

# --------------------------------------------------------------------------------------
# The paper's needle (Emerson et al., ISER 2020, "Data Collection and Network Training").
# --------------------------------------------------------------------------------------

NEEDLE_OUTER_DIAMETER_M = 1.24e-3
"""Superelastic nitinol tube OD, 1.24 mm (Emerson et al. 2020, EuroFlex GmbH)."""

NEEDLE_INNER_DIAMETER_M = 1.0e-3
"""Tube ID, 1.0 mm (Emerson et al. 2020)."""

NEEDLE_LENGTH_M = 1.3
"""Total length, 1.3 m, deployed through a bronchoscope working channel (Emerson et al. 2020)."""

NITINOL_SHEAR_MODULUS_PA = 20e9
"""Shear modulus G of superelastic nitinol, 20 GPa. Public continuum-robot codes use
11–28 GPa, most often about 20–21.5 GPa (shared/reference/LITERATURE.md, "Materials")."""

NITINOL_DENSITY_KG_PER_M3 = 6450.0
"""Density of nitinol, about 6450 kg/m³ (DESIGN.md; standard NiTi datasheet value)."""

# --------------------------------------------------------------------------------------
# The paper's experiment.
# --------------------------------------------------------------------------------------

CONTROL_RATE_HZ = 40.0
"""Controller and EM-tracker rate, 40 Hz (Emerson et al. 2020; NDI Aurora maximum rate)."""

CONTROL_PERIOD_S = 1.0 / CONTROL_RATE_HZ

INSERTION_SPEED_M_PER_S = 5e-3
"""Sliding-mode λ1 = 5 mm/s (Emerson et al. 2020)."""

ROLL_SPEED_RAD_PER_S = 2.0 * math.pi
"""Sliding-mode λ2 = 2π rad/s (Emerson et al. 2020)."""

Z_MAX_M = 0.075
"""Feature scale z_max = 75 mm, the maximum insertion depth (Emerson et al. 2020, Fig. 2)."""

TARGET_DEPTH_RANGE_M = (0.040, 0.075)
"""Targets at insertion depths 40–75 mm (Emerson et al. 2020)."""

WORKSPACE_ARC_RADIUS_M = 0.200
"""The reachable cone is bounded by arcs of 200 mm radius (Emerson et al. 2020)."""

# --------------------------------------------------------------------------------------
# EM tracking, NDI Aurora class (shared/reference/LITERATURE.md, "EM tracking").
# Datasheet figures, marked unconfirmed there: 5-DOF ≈ 0.7 mm / 0.2° RMS and
# 6-DOF ≈ 0.48 mm / 0.3° RMS. They sit inside DESIGN.md's 0.5–0.9 mm, 0.2–0.3° band.
# --------------------------------------------------------------------------------------

AURORA_5DOF_POSITION_RMS_M = 0.7e-3
AURORA_5DOF_ANGLE_RMS_RAD = math.radians(0.2)
AURORA_6DOF_POSITION_RMS_M = 0.48e-3
AURORA_6DOF_ANGLE_RMS_RAD = math.radians(0.3)

AURORA_JITTER_FRACTION = 0.14 / 0.48
"""Share of the RMS error that is white jitter: Aurora jitter ≈ 0.14 mm against ≈ 0.48 mm
6-DOF accuracy (LITERATURE.md). The same share is applied to the angular error (no separate
angular jitter figure was found)."""

EM_ERROR_CORRELATION_TIME_S = 2.0
"""Correlation time of the slowly varying part of the EM error. A modelling choice: field
errors depend on position, and the tip moves at 5 mm/s, so they change over seconds. White
error at the full accuracy RMS would make the sliding variable chatter at 40 Hz (about 170
reversals per insertion instead of the ~20 of real steering runs, DESIGN.md)."""

# --------------------------------------------------------------------------------------
# Numerical model (modelling choices, justified in models/README.md).
# --------------------------------------------------------------------------------------

DEFAULT_N_LINKS = 16
"""Chosen by the N-doubling study (tests/needle_mj/test_convergence.py, models/README.md):
doubling 16 → 32 changes the lag statistics under steering by < 0.2 % and the roll trajectory
by < 1 % of the mean lag, while 16 links keep one insertion above 200× real time."""

DEFAULT_TIMESTEP_S = 0.025 / 3
"""MuJoCo timestep: 3 substeps per 25 ms control period, the largest step that keeps the
dead band at 2π rad/s within about 1 % of m_f·L²/GJ with the `discrete` integrator; 5 ms
halves that error at 5/3 the cost (models/README.md, benchmarks/RESULTS.md)."""

TWIST_DAMPING_TIME_S = 0.001
"""Kelvin–Voigt time constant τ of the twist elements (damping = τ·GJ/Δs). It acts only on
relative rotation, so it adds nothing to the steady lag. It is needed: the `discrete`
integrator couples neighbouring links implicitly only through this damping (with τ = 0 a
base rotation reaches link i only after i steps). Larger τ loads the links at each
reversal and shortens the dead band (−1.3 % at 1.5 ms, −1.7 % at 2 ms, 2π rad/s); 1 ms
keeps it at −0.4 % (models/README.md)."""

ARMATURE_KG_M2_PER_M = 2.5e-8
"""Rotor inertia added to the roll DOFs per metre of shaft (each link gets this × its length,
so the chain's dynamics do not change with N). The physical axial inertia is ρ·J ≈ 8.6e-10
kg·m²/m; the armature regularises the friction constraint while keeping the torsion response
quasi-static: the lowest torsional mode, damped by the Kelvin–Voigt term, settles within a
few ms, far inside the 25 ms control period."""

FRICTION_SOLREF = (0.001, 1.0)
"""solref for the dry-friction constraints. MuJoCo's default (0.02, 1) lets a slipping link
coast for ~timeconst after the drive reverses (2° of overshoot at 2π rad/s with 0.01) and
lets a sticking link creep (TOOLING.md). 1 ms, below the 2·timestep that `refsafe` would
impose, is why needle.xml disables refsafe; the friction constraint is velocity-level (no
position error term) and stays stable. Dead band error: −0.3 % (1 rad/s), −0.4 % (2π rad/s)."""

FRICTION_SOLIMP = (0.999, 0.9999, 0.001, 0.5, 2.0)
"""solimp for the dry-friction constraints: impedance close to 1 so that a sticking link
cancels almost all of the applied torque (TOOLING.md: frictionloss creeps otherwise)."""

# --------------------------------------------------------------------------------------
# MJCF names. Everything is addressed by these names, never by raw offsets.
# --------------------------------------------------------------------------------------


def link_body(i: int) -> str:
    """Body of link i (1-based; link N is the tip)."""
    return f"link_{i}"


def link_frame_body(i: int) -> str:
    """Mocap body that carries link i's path (parallel-transport) frame."""
    return f"link_frame_{i}"


def roll_joint(i: int) -> str:
    """Absolute roll hinge of link i against its path frame."""
    return f"roll_{i}"


def link_geom(i: int) -> str:
    return f"link_geom_{i}"


def twist_tendon(i: int) -> str:
    """Fixed tendon q_i − q_{i−1} carrying the twist stiffness between links i−1 and i."""
    return f"twist_{i}"


ROLL_DRIVE_ACTUATOR = "roll_drive"
"""Integrated-velocity servo: its activation is α and its gain is the first twist element."""

TISSUE_GEOM = "tissue_block"
CHANNEL_GEOM_PREFIX = "channel_seg_"
OBSTACLE_GEOM_PREFIX = "obstacle_"
OBSTACLE_BODY_PREFIX = "obstacle_body_"
