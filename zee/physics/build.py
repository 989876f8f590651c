"""The MuJoCo model of a hand (and its scene), built from zee's own hand model.

The hand comes from :class:`zee.model.hand.HandModel` (the same URDF + SRDF the extractor reads), not from
MuJoCo's URDF importer: Pinocchio has already merged fixed links, resolved ``package://`` meshes and loaded
every mesh format coal reads (``.dae`` included), and zee's couplings and joint roles are the ones the
catalog was extracted with. One MuJoCo body per Pinocchio joint, welded under a mocap base body.

Defaults (where the URDF says nothing; see the README's hal_mujoco section):

* a position actuator per actuated joint, and per linear mimic joint of one (driven to the coupled reference,
  as a gear train drives every joint it couples): ``kp = effort / (KP_ERROR * range)`` (full effort at 5 % of
  the range from the reference), force ± effort; the loop's natural frequency ω from the velocity limit (a ramp
  at that speed lags 1 % of the range), 10-100 Hz; armature ``kp / ω²``, ``kv = 2·kp / ω`` (critical damping),
  so that light fingers stay stable at a 1 ms step;
* URDF ``<dynamics damping friction>`` where given, else ``PASSIVE_DAMPING`` on undriven joints;
* mass and inertia floors ``MIN_MASS`` / ``MIN_INERTIA`` for links without inertials; an inertia that is not
  physical (principal moments breaking A + B >= C, common in exported URDFs) is balanced as MuJoCo's
  ``balanceinertia`` does (its moments set to their mean), with a warning naming the links;
* the hand's own weight is compensated (``gravcomp``), as a real hand's drives hold its pose;
* mimic joints: joint equalities, nearly hard for linear couplings; non-linear ``nlFunPos`` couplings fitted by
  a quartic (MuJoCo's joint equality is a polynomial of degree 4), the fit's largest error over the leader's
  range reported;
* the hand's root is a free body welded to a mocap body (the base), so a moving base gives the hand real
  velocities and friction carries what it holds.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import coal
import mujoco
import numpy as np
import pinocchio as pin

from zee.model.hand import HandModel

log = logging.getLogger("zee.hal_mujoco")

LOCKED_RANGE = 1e-6  # rad or m: the range MuJoCo is given for a joint whose URDF limits are equal
KP_ERROR = 0.05  # fraction of the joint range at which the actuator gives its full effort
TRACK_LAG = 0.01  # fraction of the range a joint may lag behind a ramp at its velocity limit
MIN_HZ, MAX_HZ = 10.0, 100.0  # bounds of a position loop's natural frequency
PASSIVE_DAMPING = 1e-3  # N·m·s/rad (N·s/m) on joints the URDF gives no damping
MIN_MASS = 1e-3  # kg
MIN_INERTIA = 1e-8  # kg·m²
TIMESTEP = 1e-3  # s: 1 kHz physics
EQUALITY_SOLREF = (0.004, 1.0)  # stiffer than MuJoCo's default 0.02 s: couplings are gears, not springs
# Nearly hard: MuJoCo softens a joint equality by the joints' inverse inertias, and a light leader (a pinion)
# would otherwise let its followers lag by centimetres under load.
EQUALITY_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)
TIP_SOLIMP = (0.01, 0.95, 0.002, 0.5, 2.0)
CONTACT_SOLREF = (0.004, 1.0)  # stiff contacts (a few mm of overlap under a full grip, not centimetres)
FIT_SAMPLES = 401
FIT_ITERATIONS = 30
# The stated bound on a fitted coupling's error over its leader's whole range (HERI II: 0.031 rad at most).
COUPLING_ERROR_BOUND = 0.035  # rad (or m)
ROOT_MASS = 0.5  # kg, the hand's root body (welded to the base: its value matters little)
ROOT_INERTIA = 1e-3  # kg·m²

# Collision bits: hand geoms touch the world (table, objects), not each other; hand-hand contacts are the
# explicit pairs of the hand model's collision pairs (SRDF-disabled and adjacent links excluded).
HAND_CONTYPE, HAND_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 3


@dataclass(frozen=True)
class CouplingFit:
    """A mimic joint as MuJoCo's quartic of its leader; ``error`` is the largest deviation over the range."""

    follower: str
    leader: str
    coefficients: tuple[float, float, float, float, float]  # a0 + a1 x + ... + a4 x^4
    error: float
    exact: bool  # linear couplings are exact


def fit_coupling(hand: HandModel, follower: str) -> CouplingFit:
    joint = hand.joint[follower]
    assert joint.coupling is not None
    leader = hand.joint[joint.coupling.leader]
    if (linear := joint.coupling.linear) is not None:
        return CouplingFit(follower, leader.name, (linear[1], linear[0], 0.0, 0.0, 0.0), 0.0, True)
    x = np.linspace(leader.lower, leader.upper, FIT_SAMPLES)
    y = np.array([joint.coupling.value(float(v)) for v in x])
    # Near-minimax fit (Lawson's iteration: reweight towards the largest residuals): the bound that matters is
    # the worst error over the range, not the mean square.
    weights = np.ones_like(x)
    for _ in range(FIT_ITERATIONS):
        coefficients = np.polynomial.polynomial.polyfit(x, y, 4, w=np.sqrt(weights))
        residual = np.abs(np.polynomial.polynomial.polyval(x, coefficients) - y)
        weights = weights * np.sqrt(residual / max(float(residual.max()), 1e-12) + 1e-3)
        weights /= weights.mean()
    error = float(np.max(np.abs(np.polynomial.polynomial.polyval(x, coefficients) - y)))
    a0, a1, a2, a3, a4 = (float(c) for c in coefficients)
    return CouplingFit(follower, leader.name, (a0, a1, a2, a3, a4), error, False)


@dataclass
class HandIndex:
    """Where the hand's parts landed in the compiled MuJoCo model."""

    actuated: list[str]
    qpos: dict[str, int] = field(default_factory=dict)  # joint -> qpos address
    dof: dict[str, int] = field(default_factory=dict)  # joint -> dof address
    actuator: dict[str, int] = field(default_factory=dict)  # actuated joint -> actuator id
    followers: list[tuple[int, int, CouplingFit]] = field(default_factory=list)  # (actuator, leader slot, fit)
    tip_geoms: dict[str, list[int]] = field(default_factory=dict)  # finger -> geom ids of its fingertip
    hand_geoms: list[int] = field(default_factory=list)
    base_body: int = -1  # the hand's root body
    base_mocap: int = -1
    objects: dict[str, int] = field(default_factory=dict)  # object name -> body id
    fits: list[CouplingFit] = field(default_factory=list)


def _quat(rotation: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rotation, dtype=float).ravel())
    return q.tolist()


def rpy_quat(rpy: list[float]) -> list[float]:
    return _quat(pin.rpy.rpyToMatrix(*rpy))


def _joint_axis(model: pin.Model, j: int) -> tuple[str, np.ndarray]:
    """('hinge' | 'slide', axis in the joint frame) from the joint's motion subspace."""
    jm = model.joints[j]
    jd = jm.createData()
    jm.calc(jd, pin.neutral(model))
    s = np.asarray(jd.S).ravel()
    if np.linalg.norm(s[3:]) > 1e-9:
        return "hinge", s[3:] / np.linalg.norm(s[3:])
    return "slide", s[:3] / np.linalg.norm(s[:3])


def _add_geom(spec: mujoco.MjSpec, body: mujoco.MjsBody, shape: object, placement: pin.SE3, name: str) -> None:
    geom = body.add_geom()
    geom.name = name
    geom.pos = placement.translation.tolist()
    geom.quat = _quat(placement.rotation)
    if isinstance(shape, coal.Box):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_BOX, np.asarray(shape.halfSide).tolist()
    elif isinstance(shape, coal.Sphere):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [shape.radius, 0.0, 0.0]
    elif isinstance(shape, coal.Cylinder):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [shape.radius, shape.halfLength, 0.0]
    elif isinstance(shape, coal.Capsule):
        geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CAPSULE, [shape.radius, shape.halfLength, 0.0]
    elif hasattr(shape, "vertices"):
        mesh = spec.add_mesh()
        mesh.name = f"mesh_{name}"
        mesh.uservert = np.asarray(shape.vertices(), dtype=float).ravel().tolist()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX  # collision is on the convex hull anyway
        geom.type, geom.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
    else:
        raise ValueError(f"geometry '{name}': unsupported shape {type(shape).__name__}")


def physical(inertia: np.ndarray) -> bool:
    """Whether a rotational inertia (kg·m², 3×3) can be a body's: its principal moments satisfy A + B >= C."""
    a, b, c = np.linalg.eigvalsh(inertia)
    return bool(a + b >= c)


def build_hand(spec: mujoco.MjSpec, hand: HandModel, base_pos: list[float],
               base_quat: list[float]) -> list[CouplingFit]:
    """Add the hand under a mocap base body named ``base``; returns the coupling fits."""
    model = hand.model
    # The mocap body is the robot's flange; the hand's root is a free body welded to it, so that when the
    # base moves the hand has real velocities (a mocap body's are zero, and friction could not carry objects).
    base = spec.worldbody.add_body()
    base.name, base.mocap, base.pos, base.quat = "base", True, base_pos, base_quat
    root = spec.worldbody.add_body()
    root.name, root.pos, root.quat = "hand_root", base_pos, base_quat
    root.add_freejoint()
    root.explicitinertial = True
    root.mass, root.fullinertia = ROOT_MASS, [ROOT_INERTIA, ROOT_INERTIA, ROOT_INERTIA, 0.0, 0.0, 0.0]
    root.gravcomp = 1.0
    weld = spec.add_equality()
    weld.type, weld.objtype = mujoco.mjtEq.mjEQ_WELD, mujoco.mjtObj.mjOBJ_BODY
    weld.name1, weld.name2 = "base", "hand_root"
    weld.solref = list(EQUALITY_SOLREF)
    bodies: dict[int, mujoco.MjsBody] = {0: root}
    unphysical = [model.names[j] for j in range(1, model.njoints)
                  if not physical(np.asarray(model.inertias[j].inertia))]
    if unphysical:
        spec.compiler.balanceinertia = True
        log.warning("%s: the inertia below joint%s %s is not physical (principal moments A + B < C): balanced, "
                    "its moments set to their mean", hand.urdf_path.name, "s" if len(unphysical) > 1 else "",
                    ", ".join(unphysical))
    for j in range(1, model.njoints):
        parent = bodies[model.parents[j]]
        body = parent.add_body()
        placement = model.jointPlacements[j]
        body.name = f"j_{model.names[j]}"
        body.pos, body.quat = placement.translation.tolist(), _quat(placement.rotation)
        inertia = model.inertias[j]
        body.explicitinertial = True
        body.mass = max(float(inertia.mass), MIN_MASS)
        body.ipos = np.asarray(inertia.lever).tolist()
        i = np.asarray(inertia.inertia)
        body.fullinertia = [max(i[0, 0], MIN_INERTIA), max(i[1, 1], MIN_INERTIA), max(i[2, 2], MIN_INERTIA),
                            i[0, 1], i[0, 2], i[1, 2]]
        body.gravcomp = 1.0
        bodies[j] = body
        name = model.names[j]
        info = hand.joint[name]
        kind, axis = _joint_axis(model, j)
        joint = body.add_joint()
        joint.name = name
        joint.type = mujoco.mjtJoint.mjJNT_HINGE if kind == "hinge" else mujoco.mjtJoint.mjJNT_SLIDE
        joint.axis = axis.tolist()
        # A linear mimic joint is where its leader puts it (as in zee's kinematics): its own limits would only
        # fight the coupling. Non-linear couplings are clamped to the follower's limits, so those stay.
        linear_mimic = info.coupling is not None and info.coupling.linear is not None
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE if linear_mimic else mujoco.mjtLimited.mjLIMITED_TRUE
        # MuJoCo needs a range of some width: a joint the URDF locks (lower = upper, Unitree's G1 locks the hand
        # it does not use so) gets a microradian.
        joint.range = [info.lower, max(info.upper, info.lower + LOCKED_RANGE)]
        v = model.joints[j].idx_v
        damping = float(model.damping[v]) or (0.0 if info.kind == "actuated" else PASSIVE_DAMPING)
        joint.damping = [damping, 0.0, 0.0]  # MuJoCo 4: [linear, quadratic, cubic] damping
        joint.frictionloss = float(model.friction[v])
        if info.kind == "actuated" or _driven(hand, name):
            kp, kv, joint.armature = gains(info.effort, info.velocity, info.upper - info.lower)
            actuator = spec.add_actuator()
            actuator.name = name
            actuator.target = name
            actuator.trntype = mujoco.mjtTrn.mjTRN_JOINT
            actuator.set_to_position(kp=kp, kv=kv)
            actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            actuator.forcerange = [-info.effort, info.effort]
    for k, g in enumerate(hand.geom.geometryObjects):
        _add_geom(spec, bodies[g.parentJoint], g.geometry, g.placement, f"hand_{k}")
    fits = []
    for joint in hand.joints:
        if joint.coupling is None:
            continue
        fit = fit_coupling(hand, joint.name)
        eq = spec.add_equality()
        eq.type, eq.objtype = mujoco.mjtEq.mjEQ_JOINT, mujoco.mjtObj.mjOBJ_JOINT
        eq.name1, eq.name2 = fit.follower, fit.leader
        eq.data = [*fit.coefficients] + [0.0] * 7
        eq.solref = list(EQUALITY_SOLREF)
        if fit.exact:  # a fitted polynomial may leave the follower's limits at the ends: keep it soft there
            eq.solimp = list(EQUALITY_SOLIMP)
        fits.append(fit)
    return fits


def _driven(hand: HandModel, name: str) -> bool:
    """A mimic joint of an actuated leader: driven by its own actuator towards the coupled reference (a gear
    train delivers torque to every joint it couples; the equality alone, a soft constraint, would let a blocked
    follower's leader run on)."""
    coupling = hand.joint[name].coupling
    # Linear couplings only: a fitted polynomial would make the follower's actuator fight its joint limits.
    return coupling is not None and coupling.linear is not None and hand.joint[coupling.leader].kind == "actuated"


def gains(effort: float, velocity: float, span: float) -> tuple[float, float, float]:
    """(kp, kv, armature) of a joint's position loop from its URDF effort and velocity limits and its range.

    Stiffness: full effort at KP_ERROR of the range. Bandwidth ω: following a ramp at the velocity limit lags
    2·v/ω behind it, so ω is chosen for a lag of TRACK_LAG of the range, within [MIN_HZ, MAX_HZ] (MAX_HZ keeps
    the 1 ms step stable). Armature kp/ω² gives the loop that frequency, kv = 2·kp/ω damps it critically.
    """
    span = max(span, 1e-6)
    kp = effort / (KP_ERROR * span)
    omega = min(max(2 * velocity / (TRACK_LAG * span), 2 * math.pi * MIN_HZ), 2 * math.pi * MAX_HZ)
    return kp, 2 * kp / omega, kp / omega**2


def hand_collisions(spec: mujoco.MjSpec, hand: HandModel, touching: set[tuple[int, int]],
                    self_collision: str = "tips") -> None:
    """Collision bits on the hand's geoms, and an explicit pair for each hand-hand pair not already touching
    at the open pose (a description whose links overlap there must not explode).

    ``self_collision`` "tips": only fingertips of different fingers touch each other (as in hal_dummy, and as
    the catalog's poses assume: a primitive's pose is not checked against the palm); "all": every pair of the
    hand model's collision pairs (SRDF-disabled and adjacent links excluded).
    """
    tip_of = {k: f.name for f in hand.fingers for k in f.geometries}
    for k in range(len(hand.geom.geometryObjects)):
        geom = spec.geom(f"hand_{k}")
        geom.contype, geom.conaffinity = HAND_CONTYPE, HAND_CONAFFINITY
        geom.condim = 4
        geom.solref = list(CONTACT_SOLREF)
        geom.friction = [1.0, 0.005, 0.0001]
        geom.rgba = [0.85, 0.72, 0.62, 1.0]
    for a, b in hand.collision_pairs:
        tips = a in tip_of and b in tip_of and tip_of[a] != tip_of[b]
        if (a, b) in touching or (self_collision == "tips" and not tips):
            continue
        pair = spec.add_pair()
        pair.geomname1, pair.geomname2 = f"hand_{a}", f"hand_{b}"
        pair.condim = 4
        pair.solref = list(CONTACT_SOLREF)
        # Tips a pinch brings "into contact" meet within the extraction's contact tolerance: the first
        # fraction of a millimetre of overlap pushes back only gently.
        pair.solimp = list(TIP_SOLIMP)
        pair.friction = [1.0, 1.0, 0.005, 0.0001, 0.0001]


def index_hand(m: mujoco.MjModel, hand: HandModel, fits: list[CouplingFit]) -> HandIndex:
    index = HandIndex(list(hand.actuated), fits=fits)
    for joint in hand.joints:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint.name)
        index.qpos[joint.name] = int(m.jnt_qposadr[jid])
        index.dof[joint.name] = int(m.jnt_dofadr[jid])
    for name in hand.actuated:
        index.actuator[name] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
    for fit in fits:
        if _driven(hand, fit.follower):
            actuator = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, fit.follower)
            index.followers.append((actuator, hand.index(fit.leader), fit))
    index.hand_geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"hand_{k}")
                        for k in range(len(hand.geom.geometryObjects))]
    for finger in hand.fingers:
        index.tip_geoms[finger.name] = [index.hand_geoms[k] for k in finger.geometries]
    index.base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand_root")
    index.base_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")])
    return index
