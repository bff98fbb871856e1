"""Build the MuJoCo model: the committed MJCF skeleton plus N torsion links (MjSpec).

Link i (1-based, link N is the tip) is a capsule whose roll node sits at material
coordinate s_i = i·Δs from the base. Its mocap parent carries the path frame under that
node; its hinge `roll_i` is the absolute roll against that frame. Links i−1 and i are
coupled by a fixed tendon q_i − q_{i−1} of stiffness GJ/Δs (Kelvin–Voigt damping τ·GJ/Δs).
The roll drive is an integrated-velocity servo on link 1: its activation is α and its
gain GJ/Δs is the first twist element, from the base (s = 0) to node 1.

Lumping: link i owns the material [s_i − Δs/2, s_i + Δs/2] (the tip link only the last
Δs/2), so friction is lumped by the trapezoid rule. With this lumping the discrete chain
reproduces the rod's steady lag m_f·L²/(2GJ) and its twist T·L/GJ exactly.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from needle_mj import constants as C
from needle_mj.config import NeedleParams, NumericsParams
from needle_mj.geometry import mat_to_quat
from needle_mj.path import ChannelPath

def models_dir() -> Path:
    """The MJCF asset directory, from an installed wheel or from a checkout."""
    try:
        p = Path(str(resources.files("needle_mj.models")))
        if (p / "scene.xml").is_file():
            return p
    except ModuleNotFoundError:
        pass
    p = Path(__file__).resolve().parents[1] / "models"
    if (p / "scene.xml").is_file():
        return p
    raise FileNotFoundError("needle-mj MJCF assets (scene.xml) not found in the package or checkout")


def node_positions_m(needle: NeedleParams) -> np.ndarray:
    """Material coordinates s_i = i·Δs (i = 1..N) of the roll nodes, from the base."""
    return needle.link_length_m * np.arange(1, needle.n_links + 1)


def link_spans_m(needle: NeedleParams) -> np.ndarray:
    """(N, 2) material span [start, end] owned by each link (trapezoid lumping)."""
    s = node_positions_m(needle)
    h = needle.link_length_m
    return np.stack([s - h / 2, np.minimum(s + h / 2, needle.length_m)], -1)


def collar_joint(i: int) -> str:
    """Hinge of link i's tissue collar (elastic grip): it carries the link's tissue friction."""
    return f"collar_{i}"


def grip_tendon(i: int) -> str:
    """Fixed tendon q_i − c_i: the tissue's elastic hold between link i and its collar."""
    return f"grip_{i}"


def build_spec(
    needle: NeedleParams,
    numerics: NumericsParams,
    channel: ChannelPath | None = None,
    n_obstacles: int = 0,
    obstacle_max_radius_m: float = 0.005,
    obstacle_half_length_m: float = 0.04,
    elastic_grip: bool = False,
) -> mujoco.MjSpec:
    """The scene spec with N links appended, and `n_obstacles` obstacle capsules
    (`obstacle_{j}`) whose pose and size the simulator sets per trial.

    elastic_grip: also append one collar per link (`collar_i`, after every link so that the roll
    DOFs stay the first N, in order) and a grip tendon q_i − c_i (`grip_i`). The collar stands
    for the tissue next to the shaft: the tissue's Coulomb and viscous friction act on it
    (against the world) and the grip tendon, whose stiffness the simulator sets every period to
    F_i/φ_p (`TissueFriction.presliding_rad`, `TorsionChain.set_grip`), is the tissue's elastic
    hold. Its axis is irrelevant: the roll dynamics are 1-D, coupled by tendons only. Off
    (the default) the model is unchanged.

    Collision filtering: links have contype 1, obstacles conaffinity 1, nothing else
    collides. Contacts stay disabled during stepping (they must not act on the roll); the
    simulator turns them on only to query which links touch which obstacles.
    """
    spec = mujoco.MjSpec.from_file(str(models_dir() / "scene.xml"))
    spec.option.timestep = numerics.exact_timestep_s
    needle_cls = spec.find_default("needle")
    needle_cls.joint.solref_friction = list(numerics.friction_solref)
    needle_cls.joint.solimp_friction = list(numerics.friction_solimp)

    n, h = needle.n_links, needle.link_length_m
    gj = needle.torsional_rigidity_nm2
    ro, ri = needle.outer_diameter_m / 2, needle.inner_diameter_m / 2
    area = np.pi * (ro**2 - ri**2)
    spans = link_spans_m(needle)
    # initial poses: straight along −z behind the entry point until the channel is known
    sigma0 = node_positions_m(needle) - needle.length_m
    if channel is not None:
        pos0, frames0 = channel.pose(sigma0)
    else:
        pos0 = np.stack([np.zeros(n), np.zeros(n), sigma0], -1)
        frames0 = np.repeat(np.eye(3)[None], n, 0)
    quat0 = mat_to_quat(frames0)

    for i in range(1, n + 1):
        length = float(spans[i - 1, 1] - spans[i - 1, 0])
        frame = spec.worldbody.add_body(name=C.link_frame_body(i), mocap=True, pos=pos0[i - 1], quat=quat0[i - 1])
        link = frame.add_body(name=C.link_body(i))
        mass = float(needle.density_kg_per_m3 * area * length)
        i_axial = mass * (ro**2 + ri**2) / 2
        i_perp = mass * ((ro**2 + ri**2) / 4 + length**2 / 12)
        link.explicitinertial = True
        link.mass = mass
        link.inertia = [i_perp, i_perp, i_axial]
        link.add_joint(default=needle_cls, name=C.roll_joint(i), armature=numerics.armature_kg_m2_per_m * length)
        # the capsule spans the link's material, centred on the node except at the tip
        centre = 0.0 if i < n else -h / 4
        link.add_geom(
            default=needle_cls, name=C.link_geom(i), size=[ro, max(length / 2 - ro, 1e-5), 0.0], pos=[0, 0, centre],
            material="tip" if i == n else "nitinol", contype=1 if n_obstacles else 0,
        )

    k = gj / h
    for i in range(2, n + 1):
        t = spec.add_tendon(name=C.twist_tendon(i), stiffness=[k, 0, 0], damping=[numerics.twist_damping_time_s * k, 0, 0])
        t.wrap_joint(C.roll_joint(i), 1.0)
        t.wrap_joint(C.roll_joint(i - 1), -1.0)

    if elastic_grip:
        for i in range(1, n + 1):
            length = float(spans[i - 1, 1] - spans[i - 1, 0])
            # a world body away from the scene; negligible mass, and the link's armature (the
            # same regularisation of the friction constraint it now carries)
            collar = spec.worldbody.add_body(name=f"collar_body_{i}", pos=[0.0, 0.0, -2.0 - 0.01 * i])
            collar.explicitinertial = True
            collar.mass = 1e-9
            collar.inertia = [1e-15, 1e-15, 1e-15]
            collar.add_joint(default=needle_cls, name=collar_joint(i), armature=numerics.armature_kg_m2_per_m * length)
        for i in range(1, n + 1):
            t = spec.add_tendon(name=grip_tendon(i), stiffness=[0.0, 0, 0], damping=[0.0, 0, 0])
            t.wrap_joint(C.roll_joint(i), 1.0)
            t.wrap_joint(collar_joint(i), -1.0)

    spec.add_actuator(
        name=C.ROLL_DRIVE_ACTUATOR,
        target=C.roll_joint(1),
        trntype=mujoco.mjtTrn.mjTRN_JOINT,
        dyntype=mujoco.mjtDyn.mjDYN_INTEGRATOR,
        gaintype=mujoco.mjtGain.mjGAIN_FIXED,
        biastype=mujoco.mjtBias.mjBIAS_AFFINE,
        gainprm=[k] + [0.0] * 9,
        biasprm=[0.0, -k, 0.0] + [0.0] * 7,
        # force uses the activation after this step's integration: no one-step lag of α
        actearly=True,
    )

    if channel is not None:
        stride = max(1, int(round(C.CHANNEL_DISPLAY_SEGMENT_M / np.diff(channel.sigma_m).mean())))
        pts = channel.positions_m[::stride]
        if not np.allclose(pts[-1], channel.positions_m[-1]):
            pts = np.vstack([pts, channel.positions_m[-1]])
        for j in range(len(pts) - 1):
            spec.worldbody.add_geom(
                name=f"{C.CHANNEL_GEOM_PREFIX}{j}", default=spec.find_default("channel"),
                type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=np.concatenate([pts[j], pts[j + 1]]),
                size=[C.CHANNEL_RADIUS_M, 0, 0],
            )

    # Each obstacle is a capsule on its own mocap body, compiled at its largest size: MuJoCo's
    # collision bounds are built at compile time, so per-trial poses go through the mocap
    # body and per-trial radii only ever shrink the geom inside its compiled bounds.
    for j in range(n_obstacles):
        body = spec.worldbody.add_body(name=f"{C.OBSTACLE_BODY_PREFIX}{j}", mocap=True, pos=[0.0, 0.0, -1.0 - j])
        body.add_geom(
            name=f"{C.OBSTACLE_GEOM_PREFIX}{j}", default=spec.find_default("obstacle"),
            type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[obstacle_max_radius_m, obstacle_half_length_m, 0.0],
            conaffinity=1,
        )
    return spec


__all__ = ["build_spec", "collar_joint", "grip_tendon", "link_spans_m", "models_dir", "node_positions_m"]
