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
11–28 GPa, most often about 20–21.5 GPa (docs/literature.md, "Materials")."""

NITINOL_DENSITY_KG_PER_M3 = 6450.0
"""Density of nitinol, about 6450 kg/m³ (docs/design.md; standard NiTi datasheet value)."""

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
# EM tracking, NDI Aurora class (docs/literature.md, "EM tracking").
# Datasheet figures, marked unconfirmed there: 5-DOF ≈ 0.7 mm / 0.2° RMS and
# 6-DOF ≈ 0.48 mm / 0.3° RMS. They sit inside docs/design.md's 0.5–0.9 mm, 0.2–0.3° band.
# --------------------------------------------------------------------------------------

AURORA_5DOF_POSITION_RMS_M = 0.7e-3
AURORA_5DOF_ANGLE_RMS_RAD = math.radians(0.2)
AURORA_6DOF_POSITION_RMS_M = 0.48e-3
AURORA_6DOF_ANGLE_RMS_RAD = math.radians(0.3)

AURORA_JITTER_FRACTION = 0.14 / 0.48
"""Share of the RMS error that is white jitter: Aurora jitter ≈ 0.14 mm against ≈ 0.48 mm
6-DOF accuracy (docs/literature.md). The same share is applied to the angular error (no separate
angular jitter figure was found)."""

EM_ERROR_CORRELATION_TIME_S = 2.0
"""Correlation time of the slowly varying part of the EM error. A modelling choice: field
errors depend on position, and the tip moves at 5 mm/s, so they change over seconds. White
error at the full accuracy RMS would make the sliding variable chatter at 40 Hz (about 170
reversals per insertion instead of the ~20 of real steering runs, docs/design.md)."""

# --------------------------------------------------------------------------------------
# Numerical model (modelling choices, justified in models/README.md).
# --------------------------------------------------------------------------------------

DEFAULT_N_LINKS = 16
"""Chosen by the N-doubling study (tests/needle_mj/test_convergence.py, models/README.md):
doubling 16 → 32 changes the lag statistics under steering by < 0.2 % and the roll trajectory
by < 1 % of the mean lag, while 16 links keep one insertion above 200× real time."""

DEFAULT_TIMESTEP_S = CONTROL_PERIOD_S / 3
"""MuJoCo timestep: 3 substeps per 25 ms control period (25/3 ms), the largest step that keeps
every validation inside its margin with the `discrete` integrator: dead band −0.32 % (1 rad/s)
and −0.40 % (2π rad/s) of m_f·L²/GJ, and a frictionless tip within 0.42 mrad of α through
rate steps (tolerance 2 mrad, tests/needle_mj/test_simulator.py); halving it changes the
steering lag by < 1 % of its mean (tests/needle_mj/test_convergence.py). 2 substeps would cut
the MuJoCo cost by about 30 % (measured 2026-12-17) but double the 1 rad/s dead band error
(−0.69 %) and let the frictionless tip trail α by up to 4.7 mrad after a rate step, 11× more
(models/README.md)."""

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
lets a sticking link creep (docs/tooling.md). 1 ms, below the 2·timestep that `refsafe` would
impose, is why needle.xml disables refsafe; the friction constraint is velocity-level (no
position error term) and stays stable. Dead band error: −0.3 % (1 rad/s), −0.4 % (2π rad/s)."""

FRICTION_SOLIMP = (0.999, 0.9999, 0.001, 0.5, 2.0)
"""solimp for the dry-friction constraints: impedance close to 1 so that a sticking link
cancels almost all of the applied torque (docs/tooling.md: frictionloss creeps otherwise)."""

CHANNEL_RADIUS_M = 1.4e-3
"""Display radius of the bronchoscope working channel: 2.8 mm channels are common (therapeutic
bronchoscopes have 2.0-3.2 mm). Drawing only: the channel acts through its friction, not a geom."""

CHANNEL_DISPLAY_SEGMENT_M = 0.02
"""Length of the capsules that draw the channel centreline in the MJCF scene: the default
route's tightest bend (κ = 8 /m) deviates from a 20 mm chord by κ·l²/8 = 0.4 mm, well inside the
channel radius. Drawing only."""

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
"""The tissue block geom of models/scene.xml (its size and position are set there, once)."""
CHANNEL_GEOM_PREFIX = "channel_seg_"
OBSTACLE_GEOM_PREFIX = "obstacle_"
OBSTACLE_BODY_PREFIX = "obstacle_body_"

# --------------------------------------------------------------------------------------
# Plausibility bounds (issue 14). A value beyond a `refuse_*` limit cannot be physical for
# this model and is refused; one beyond a `warn_*` limit is merely unusual and gets a
# one-line warning. Each bound's reason is its source; models/README.md has the table.
# --------------------------------------------------------------------------------------


class PlausibleRange:
    """Limits for one quantity, in its SI unit: refuse < refuse_below or > refuse_above;
    warn < warn_below or > warn_above (None: no limit on that side). `reason` says why the
    upper limits, `reason_below` why the lower ones (default: `reason`), in one short line."""

    __slots__ = ("unit", "refuse_below", "warn_below", "warn_above", "refuse_above", "reason", "reason_below")

    def __init__(self, unit: str, *, refuse_below: float | None = None, warn_below: float | None = None,
                 warn_above: float | None = None, refuse_above: float | None = None, reason: str,
                 reason_below: str | None = None) -> None:
        self.unit, self.reason = unit, reason
        self.reason_below = reason_below or reason
        self.refuse_below, self.warn_below = refuse_below, warn_below
        self.warn_above, self.refuse_above = warn_above, refuse_above

    def __repr__(self) -> str:
        return (f"PlausibleRange({self.unit!r}, refuse < {self.refuse_below}, warn < {self.warn_below}, "
                f"warn > {self.warn_above}, refuse > {self.refuse_above})")


NEEDLE_LENGTH_BOUNDS = PlausibleRange(
    "m", refuse_below=1e-3, warn_below=0.05, warn_above=3.0, refuse_above=10.0,
    reason="no flexible endoscopic tool is longer than ~2.3 m",
    reason_below="under 5 cm it cannot reach 40-75 mm targets; under 1 mm it is no slender rod",
)
"""Flexible instruments: bronchoscope working length ~0.6 m, colonoscope ~1.7 m, double-balloon
enteroscope 2.3 m (the longest). Under 5 cm a needle cannot reach the 40-75 mm targets; under
1 mm it is no longer than its own diameter and GJ/Δs torsion does not apply."""

NEEDLE_OUTER_DIAMETER_BOUNDS = PlausibleRange(
    "m", refuse_below=5e-5, warn_below=2e-4, warn_above=3.2e-3, refuse_above=1e-2,
    reason="needle tubes end at 8 G (4.2 mm); bronchoscope channels are 1.2-3.2 mm",
    reason_below="the finest needle tube is 34 G (0.16 mm)",
)
"""Hypodermic gauges (ISO 9626): 34 G = 0.16 mm to 8 G = 4.2 mm. Bronchoscope working channels
are 1.2-3.2 mm, so a wider tube does not fit the setup modelled here; above 10 mm it is not a
needle."""

SHEAR_MODULUS_BOUNDS = PlausibleRange(
    "Pa", refuse_below=1e5, warn_below=5e9, warn_above=1e11, refuse_above=6e11,
    reason="diamond (535 GPa) is the stiffest solid; needle metals are 11-80 GPa",
    reason_below="a tube softer than silicone (0.3 MPa) buckles; nitinol is 11-28 GPa",
)
"""Diamond (G ≈ 535 GPa) is the stiffest known solid. A tube softer than soft silicone
(G ≈ 0.3 MPa) buckles before it cuts. Needle metals: nitinol 11-28 GPa (docs/literature.md),
stainless steel ≈ 77 GPa; polymers and tungsten (161 GPa) lie outside the warn band."""

DENSITY_BOUNDS = PlausibleRange(
    "kg/m³", refuse_below=100.0, warn_below=900.0, warn_above=2.0e4, refuse_above=2.3e4,
    reason="no element is denser than osmium (22 590 kg/m³)",
    reason_below="tube polymers start near 900 kg/m³; below 100 only foams",
)
"""Osmium, the densest element: 22 590 kg/m³. Tube materials: polymers ~900-2200, nitinol
6450, steel ~7900, tungsten 19 300. Below 100 kg/m³ only foams and aerogels."""

CURVATURE_BOUNDS = PlausibleRange(
    "1/m", warn_above=100.0, refuse_above=1000.0,
    reason="bevel-tip radii are tens to hundreds of mm; under 1 mm no tube bends",
)
"""Bevel-tip needles curve with radii from tens of mm (flexible, pre-bent or laser-patterned
tips) to hundreds of mm (docs/literature.md): κ up to ~50 /m; a bent bronchoscope tip ~100 /m. A
radius under 1 mm is below the needle's own diameter scale and would strain nitinol far
beyond its ~8 % recoverable strain (κ·OD/2 = 0.6 at OD 1.24 mm)."""

COULOMB_FRICTION_BOUNDS = PlausibleRange(
    "N·m/m", warn_above=0.1, refuse_above=20.0,
    reason="m = μ·p·π·OD²/2: gelatin 0.011, 0.1 needs p > 100 kPa, μ ≤ 1, p ≤ 1 MPa, OD ≤ 3.2 mm give ≤ 16",
)
"""Torsional Coulomb friction per length m = μ·p·π·OD²/2 (contact pressure p over the
circumference, lever OD/2). Gelatin: μ 0.3, p ~ E ~ 15 kPa (docs/literature.md), OD 1.24 mm gives
0.011, the calibrated 0.0107. 0.1 needs p > 100 kPa, stiffer than soft tissue; μ ≤ 1, p ≤ 1 MPa
(beyond soft-tissue failure stress) and OD ≤ 3.2 mm bound it by 16."""

VISCOUS_FRICTION_BOUNDS = PlausibleRange(
    "N·m·s/m", warn_above=0.1 / ROLL_SPEED_RAD_PER_S, refuse_above=20.0 / ROLL_SPEED_RAD_PER_S,
    reason="at λ2 = 2π rad/s the viscous torque would pass the Coulomb limits",
)
"""The Coulomb limits divided by the controller's roll speed λ2 = 2π rad/s."""

LEARNING_RATE_BOUNDS = PlausibleRange(
    "-", warn_above=0.1, refuse_above=1.0,
    reason="Adam moves each weight by ~lr per step; initial weights are ~0.18",
)
"""Adam moves every weight by about the learning rate per step: at ≥ 1 each step exceeds the
scale of the initial weights (1/√30 ≈ 0.18). Kingma & Ba (2015) recommend 1e-3 and the default
here is 5e-3, so above 0.1 is unusual."""

DEFAULT_FINETUNE_LR = 1e-3
"""Adam learning rate for fine-tuning (`train --init`, `learning-curve`): a fifth of the
from-scratch 5e-3, so that the first steps on a handful of real insertions refine the pretrained
weights instead of erasing them. Kept here, beside LEARNING_RATE_BOUNDS, so that the command line
shows it as a default without importing the estimators (docs/conventions.md "Code layout")."""

# Issue 24: bounds on the inputs that size loops or memory, or that no physical setup can have
# (pre-wind, spreads, noise levels), in the same scheme.

NITINOL_MAX_SHEAR_STRAIN = math.sqrt(3.0) * 0.08
"""Largest shear strain a superelastic nitinol tube takes back, ≈ 0.139: its recoverable strain
is about 8 % (the figure CURVATURE_BOUNDS uses), and in pure shear the von Mises equivalent strain
is γ/√3. An upper bound, so a twist beyond it is not elastic for any nitinol tube."""

PREWIND_ELASTIC_LIMIT_RAD = NITINOL_MAX_SHEAR_STRAIN * 2.0 * NEEDLE_LENGTH_M / NEEDLE_OUTER_DIAMETER_M
"""The most twist the paper's needle can hold elastically, ≈ 291 rad (46 turns): the outer fibre's
shear strain is γ = (OD/2)·dφ/ds, so the twist rate is at most 2γ_max/OD and, uniform along the
whole 1.3 m, the twist 2γ_max·L/OD (`NITINOL_MAX_SHEAR_STRAIN`)."""

PREWIND_BOUNDS = PlausibleRange(
    "rad", refuse_below=-PREWIND_ELASTIC_LIMIT_RAD, warn_below=-4.0 * math.pi, warn_above=4.0 * math.pi,
    refuse_above=PREWIND_ELASTIC_LIMIT_RAD,
    reason="2 turns saturate the twist at its steady lag; 46 (2γL/OD) pass nitinol's ~14 % shear strain",
)
"""Twist carried into an insertion (`SetupParams.prewind_rad`, `replay --prewind-rad`, a calibration
record's `prewind_rad`; either sign where the entry allows it). Refused beyond the needle's elastic
limit `PREWIND_ELASTIC_LIMIT_RAD`; it also sizes the wind-up loops (one control period per
2π·25 ms of wind), so the refusal keeps those under ~1900 periods. Unusual beyond two turns:
winding a Coulomb-held shaft further only adds rigid rotation once the twist has reached its
steady lag m_f·L²/(2GJ) (validation.py; about 1.7 rad for the gelatin setup), so it buys nothing
but reset time. Calibration fits it within ±2π."""

TRACKER_POSITION_ERROR_BOUNDS = PlausibleRange(
    "m", refuse_below=-0.5, warn_below=-5e-3, warn_above=5e-3, refuse_above=0.5,
    reason="an EM field generator's volume is ~0.5 m across; Aurora-class RMS is 0.5-0.9 mm",
)
"""A position error of the tracker or of a fiducial (the 5-DOF and 6-DOF position RMS, the bias
and its spread, the registration fiducials' noise). An EM tracker reports only inside its field
generator's measurement volume, about 0.5 m across for the NDI Aurora, so no error of it can be
larger. Aurora-class accuracy is 0.5-0.9 mm RMS (docs/design.md; the lung preset 0.9 mm, its
fiducials 1 mm); a few mm only in strongly distorted fields, so above 5 mm is unusual."""

TRACKER_ANGLE_ERROR_BOUNDS = PlausibleRange(
    "rad", warn_above=0.2, refuse_above=math.pi,
    reason="no rotation error exceeds a half turn (π rad); Aurora-class axis RMS is 0.2-0.3°, a coil's roll ~2°",
)
"""An orientation error RMS of the tracker (5-DOF and 6-DOF axis, 6-DOF roll). A rotation angle
lies in [0, π], so its RMS cannot exceed π. Aurora-class axis error is 0.2-0.3° (docs/design.md);
a needle-sized 6-DOF coil reads its roll far noisier (pts1to60: 1.8°, the gelatin preset), so
above 0.2 rad (11°) is unusual."""

FIELD_DISTORTION_BOUNDS = PlausibleRange(
    "-", warn_above=0.1, refuse_above=1.0,
    reason="p̂ = (I + D)p: entries of std 1 often make I + D singular; field distortion is percents",
)
"""Std of the entries of the per-insertion field-distortion matrix D (`SensorParams.distortion_per_m`).
At std 1, I + D is often singular or inverted: the tracker would fold space, which no field does.
Metal near the field gives distortions of percents (the lung preset, next to the bronchoscope,
1 %), so above 10 % is unusual."""

CURVATURE_SPREAD_BOUNDS = PlausibleRange(
    "1/m", warn_above=10.0, refuse_above=1000.0,
    reason="κ is drawn normal, never capped: past 1000 1/m no tube bends; the presets' std is 0.4-0.8 1/m",
)
"""Std of the bevel-tip curvature between insertions (`TissueCurvature.spread_per_m`). κ is drawn
normal (floored at a quarter of the mean, never capped), so a std past CURVATURE_BOUNDS' refuse
limit draws impossible curvatures; above 10 1/m, more than the mean κ of any preset, the
insertions are of different tissues."""

DEPTH_VARIATION_BOUNDS = PlausibleRange(
    "-", warn_above=1.0, refuse_above=10.0,
    reason="the unit field clipped at 0: at 1 the profile is 0 over 16 % of the depth, at 10 over 46 % and 31× at 3σ",
)
"""Relative std of curvature or Coulomb friction along depth (`depth_variation`). The profile is
the mean × max(0, 1 + v·g) with g a unit-variance smooth field: above 1 it vanishes over more
than 16 % of the depth (a tissue with holes, unusual; the presets' are 0.03-0.6), at 10 over 46 %
while reaching 31× the mean at 3σ, which no one tissue does."""

LOG_SPREAD_BOUNDS = PlausibleRange(
    "-", warn_above=1.0, refuse_above=3.0,
    reason="log-normal σ: at 3σ the scale is e^(3σ), ×20 at 1, ×8100 at 3 (past any tissue's friction)",
)
"""Log-normal sigma of the per-insertion Coulomb friction scale (`TissueFriction.coulomb_spread`).
At σ = 3 one insertion in 700 has e^9 ≈ 8100× the mean friction: past COULOMB_FRICTION_BOUNDS
from any preset's friction. The presets' are 0.15-0.4, so above 1 (×20 at 3σ) is unusual."""

CHANNEL_CURVATURE_FRICTION_BOUNDS = PlausibleRange(
    "N·m", warn_above=COULOMB_FRICTION_BOUNDS.warn_above / 8.0, refuse_above=COULOMB_FRICTION_BOUNDS.refuse_above / 8.0,
    reason="c·κ at the default route's 8 1/m bend would pass the Coulomb limits",
)
"""The channel's capstan-like Coulomb term c (`SetupParams.coulomb_curvature_nm`): it adds c·|κ|
N·m/m in a bend of curvature κ, so the Coulomb limits divided by the default route's tightest
bend, 8 1/m."""

CORRELATION_LENGTH_BOUNDS = PlausibleRange(
    "m", refuse_below=1e-6, warn_below=1e-4,
    reason="below 1 µm no tissue property varies smoothly; the tissue tables sample every 0.1 mm",
)
"""Correlation length of a tissue property along depth (`correlation_length_m`). Below a micrometre,
a tenth of a cell, there is no smooth field to describe (and 1/ℓ, the spread of the field's
frequencies, overflows as ℓ → 0); below the 0.1 mm grid of the tissue tables the field is
aliased, which is unusual."""

TIMESTEP_BOUNDS = PlausibleRange(
    "s", refuse_below=CONTROL_PERIOD_S / 1000.0, warn_below=CONTROL_PERIOD_S / 30.0,
    reason="over 1000 MuJoCo steps per 25 ms period run slower than real time; 10× the 3 validated steps change < 1 %",
)
"""MuJoCo timestep (`NumericsParams.timestep_s`): it sets the substeps per control period, the
inner loop of every rollout. At over 1000 substeps an insertion runs slower than real time (the
budget is ≥ 300×). The default has 3 (`DEFAULT_TIMESTEP_S`; halving it changes the lag by < 1 %),
so more than 30 is unusual."""
