"""The physics core of hal_mujoco: one hand in one scene, stepped by the HAL. No Zenoh, no threads.

``step(seconds)`` advances the physics in ``TIMESTEP`` steps; base moves are interpolated over simulated time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from schemas.messages import BlockedBy
from schemas.sim import ObjectState, Scene
from zee.model.hand import HandModel
from zee.physics.build import TIMESTEP, HandIndex, build_hand, hand_collisions, index_hand, rpy_quat
from zee.physics.scene import SceneError, add_world

MOVED_WITH_HAND_M = 0.01  # an object whose offset from the hand changed less than this moved with it
INSIDE_DEPTH_M = 1e-4  # penetration at the open pose that makes a scene refuse an object
STALL_SPEED = 0.02  # a joint touching something, slower than this fraction of its velocity limit ...
STALL_LAG = 0.005  # ... behind its reference by more than this fraction of its range (the commander's tolerance)
STALL_HOLD_S = 0.05  # ... for this long (simulated) is blocked


@dataclass
class BaseMotion:
    start: np.ndarray
    offset: np.ndarray
    t0: float
    duration: float
    objects_before: dict[str, np.ndarray]  # object offsets from the base when the move began
    world_before: dict[str, np.ndarray]


class SimHand:
    """A hand on a mocap base in a scene. ``scene_file`` names the file in errors; ``self_collision`` is
    "tips" or "all" (see :func:`~zee.physics.build.hand_collisions`)."""

    def __init__(self, hand: HandModel, scene: Scene, scene_file: Path | None = None,
                 timestep: float = TIMESTEP, self_collision: str = "tips") -> None:
        self.hand = hand
        self.scene = scene
        spec = mujoco.MjSpec()
        spec.modelname = hand.name
        spec.compiler.degree = False  # URDF and zee speak radians
        spec.option.timestep = timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # friction cones that hold objects without drift
        spec.option.impratio = 10.0
        spec.option.noslip_iterations = 3  # no creep: a held object does not slide out over seconds (7.8 -> 1.4 mm)
        spec.option.tolerance = 1e-6  # fewer solver iterations; the contact forces settle as well
        spec.visual.global_.offwidth, spec.visual.global_.offheight = 1280, 960
        self.fits = build_hand(spec, hand, scene.base.position, rpy_quat(scene.base.rpy))
        hand_collisions(spec, hand, self._touching_at_open(), self_collision)
        add_world(spec, scene, scene_file)
        cam = spec.worldbody.add_camera()
        cam.name = "overview"
        base = np.array(scene.base.position)
        cam.pos = (base + np.array([0.25, -0.35, 0.2])).tolist()
        cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
        cam.targetbody = "base"
        try:
            self.model = spec.compile()
        except ValueError as exc:  # MuJoCo's compiler: an unusable object (a degenerate mesh, ...)
            raise SceneError(f"MuJoCo cannot build the scene: {exc}", scene_file) from None
        self.data = mujoco.MjData(self.model)
        self.index: HandIndex = index_hand(self.model, hand, self.fits)
        for name in scene.objects:
            self.index.objects[name.name] = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"obj_{name.name}")
        self._act_q = np.array([self.index.qpos[n] for n in hand.actuated])
        self._act_v = np.array([self.index.dof[n] for n in hand.actuated])
        self._act_u = np.array([self.index.actuator[n] for n in hand.actuated])
        self._others = [j.name for j in hand.joints if j.kind != "actuated"]
        self._effort = np.array([hand.joint[n].effort for n in hand.actuated])
        self._velocity = np.array([hand.joint[n].velocity for n in hand.actuated])
        self._blocked_since = np.full(len(hand.actuated), np.inf)
        self._slow = STALL_SPEED * self._velocity
        self._lag_tolerance = STALL_LAG * (hand.upper - hand.lower)
        self._hand_geom_set = set(self.index.hand_geoms)
        self._moved_geoms = {n: self._geoms_moved_by(n) for n in hand.actuated}
        self._fingers = list(self.index.tip_geoms)
        self._geom_finger = np.full(self.model.ngeom, len(self._fingers), dtype=int)  # geom -> finger slot
        for k, finger in enumerate(self._fingers):
            self._geom_finger[self.index.tip_geoms[finger]] = k
        followers = [(a, hand.joint[fit.follower]) for a, _, fit in self.index.followers]
        self._follower_effort = {a: j.effort for a, j in followers}
        full = hand.full_positions(hand.open_q)
        for joint, value in zip(hand.joints, full, strict=True):
            self.data.qpos[self.index.qpos[joint.name]] = value
        self.set_reference(hand.open_q)
        mujoco.mj_forward(self.model, self.data)
        self._check_objects_outside(scene_file)
        self.motion: BaseMotion | None = None
        self.last_motion: BaseMotion | None = None
        self.steps = 0

    # ------------------------------------------------------------------------------------------ building

    def _touching_at_open(self) -> set[tuple[int, int]]:
        hand = self.hand
        geom = pin.GeometryModel()
        for obj in hand.geom.geometryObjects:
            geom.addGeometryObject(obj)
        for a, b in hand.collision_pairs:
            geom.addCollisionPair(pin.CollisionPair(a, b))
        data, gdata = hand.model.createData(), pin.GeometryData(geom)
        q = hand.pin_configuration(hand.full_positions(hand.open_q))
        pin.computeCollisions(hand.model, data, geom, gdata, q, False)
        return {hand.collision_pairs[k] for k, r in enumerate(gdata.collisionResults) if r.isCollision()}

    def _check_objects_outside(self, scene_file: Path | None) -> None:
        hand_geoms = set(self.index.hand_geoms)
        body_of = {body: k for k, body in enumerate(self.index.objects.values())}
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if c.dist > -INSIDE_DEPTH_M or not ({g1, g2} & hand_geoms):
                continue
            other = g2 if g1 in hand_geoms else g1
            k = body_of.get(int(self.model.geom_bodyid[other]))
            if k is not None:
                name = self.scene.objects[k].name
                raise SceneError(f"object '{name}' overlaps the hand at its open pose by {-c.dist * 1000:.1f} mm",
                                 scene_file, None, f"objects[{k}].pose")

    # ------------------------------------------------------------------------------------------- running

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def set_reference(self, position: np.ndarray, max_effort: np.ndarray | None = None) -> None:
        """Actuated joints' references; coupled joints follow through the fitted coupling. A max effort
        below a joint's limit scales its followers' force ranges alike."""
        self.data.ctrl[self._act_u] = position
        limit = self._effort if max_effort is None else np.minimum(self._effort, max_effort)
        forcerange = self.model.actuator_forcerange
        forcerange[self._act_u, 0], forcerange[self._act_u, 1] = -limit, limit
        for actuator, leader, fit in self.index.followers:
            x = float(position[leader])
            value = sum(c * x**k for k, c in enumerate(fit.coefficients))
            self.data.ctrl[actuator] = value
            scale = limit[leader] / self._effort[leader]
            forcerange[actuator] = (-scale * self._follower_effort[actuator], scale * self._follower_effort[actuator])

    def step(self, seconds: float) -> int:
        """Advance by ``seconds`` (whole physics steps, at least one); returns the steps taken."""
        n = max(1, round(seconds / self.timestep))
        for _ in range(n):
            self._move_base()
            mujoco.mj_step(self.model, self.data)
        self.steps += n
        return n

    def copy_data(self) -> mujoco.MjData:
        """A copy of the simulation's state, to render while the physics keeps stepping."""
        data = mujoco.MjData(self.model)
        mujoco.mj_copyData(data, self.model, self.data)
        return data

    def move_base(self, offset: list[float], duration: float) -> None:
        """Start moving the base by ``offset`` (world frame) over ``duration`` simulated seconds."""
        start = self.base_position()
        self.motion = BaseMotion(start, np.asarray(offset, dtype=float), self.time, duration,
                                 {n: self._relative(b) for n, b in self.index.objects.items()},
                                 {n: self.data.xpos[b].copy() for n, b in self.index.objects.items()})
        self.last_motion = self.motion

    def _move_base(self) -> None:
        motion = self.motion
        if motion is None:
            return
        s = min(max((self.time - motion.t0) / motion.duration, 0.0), 1.0)
        s = s * s * (3 - 2 * s)  # smooth start and stop: no jerk on the grasp
        self.data.mocap_pos[self.index.base_mocap] = motion.start + s * motion.offset
        if s >= 1.0:
            self.motion = None

    def base_position(self) -> np.ndarray:
        return self.data.mocap_pos[self.index.base_mocap].copy()

    def _relative(self, body: int) -> np.ndarray:
        """Object position in the base frame."""
        base = self.index.base_body
        rotation = self.data.xmat[base].reshape(3, 3)
        return rotation.T @ (self.data.xpos[body] - self.data.xpos[base])

    # ------------------------------------------------------------------------------------------- reading

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and actuator efforts of the actuated joints."""
        d = self.data
        return d.qpos[self._act_q].copy(), d.qvel[self._act_v].copy(), d.actuator_force[self._act_u].copy()

    def other_joints(self) -> dict[str, tuple[float, float, float]]:
        """Mimic and passive joints: name -> (position, velocity, effort 0)."""
        d = self.data
        return {n: (float(d.qpos[self.index.qpos[n]]), float(d.qvel[self.index.dof[n]]), 0.0) for n in self._others}

    def _touching(self) -> tuple[set[int], set[int]]:
        """Hand geoms in contact with the world (objects, table), and with the hand itself."""
        world: set[int] = set()
        itself: set[int] = set()
        hand = self._hand_geom_set
        for g1, g2 in self.data.contact.geom[: self.data.ncon].tolist():
            if g1 in hand and g2 in hand:
                itself.update((g1, g2))
            elif g1 in hand or g2 in hand:
                world.add(g1 if g1 in hand else g2)
        return world, itself

    def stalled(self, position: np.ndarray, velocity: np.ndarray) -> tuple[list[str], list[BlockedBy]]:
        """Actuated joints blocked by a contact, and by what: a link the joint moves touches something, the
        joint is still and pushes towards a reference beyond the commander's tolerance, for STALL_HOLD_S of
        simulated time (a finger brushing past an object is not held by it). Call once per cycle."""
        world, itself = self._touching()
        lag = self.data.ctrl[self._act_u] - position
        candidate = (np.abs(velocity) <= self._slow) & (np.abs(lag) > self._lag_tolerance)
        now = self.time
        since = self._blocked_since
        stalled, by = [], []
        for i, name in enumerate(self.hand.actuated):
            moved = self._moved_geoms[name]
            what = (BlockedBy.OBJECT if not moved.isdisjoint(world) else
                    BlockedBy.FINGER if not moved.isdisjoint(itself) else None)
            if not candidate[i] or what is None:
                since[i] = np.inf
                continue
            since[i] = min(since[i], now)
            if now - since[i] >= STALL_HOLD_S:
                stalled.append(name)
                by.append(what)
        return stalled, by

    def _geoms_moved_by(self, joint: str) -> frozenset[int]:
        """Geoms on the bodies below ``joint`` or below any joint that mimics it."""
        m = self.model
        movers = {joint} | {j.name for j in self.hand.joints if j.coupling is not None and j.coupling.leader == joint}
        roots = {int(m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]) for n in movers}

        def below(body: int) -> bool:
            while body > 0:
                if body in roots:
                    return True
                body = int(m.body_parentid[body])
            return False

        return frozenset(g for g in self.index.hand_geoms if below(int(m.geom_bodyid[g])))

    def tip_forces(self) -> dict[str, float]:
        """Finger -> total contact normal force on its fingertip geometry, N (the solver's normal forces, the
        first row of each contact in ``efc_force``)."""
        totals = np.zeros(len(self._fingers) + 1)  # the last slot collects contacts of no fingertip
        ncon = self.data.ncon
        if ncon:
            contact = self.data.contact
            address = contact.efc_address[:ncon]
            normal = np.where(address >= 0, np.abs(self.data.efc_force[np.maximum(address, 0)]), 0.0)
            owners = self._geom_finger[contact.geom[:ncon]]  # ncon x 2: finger slot of each geom
            for side in (0, 1):
                totals += np.bincount(owners[:, side], weights=normal, minlength=len(totals))
        return {f: float(totals[k]) for k, f in enumerate(self._fingers)}

    def objects(self) -> list[ObjectState]:
        motion = self.last_motion
        states = []
        for name, body in self.index.objects.items():
            relative = self._relative(body)
            world = self.data.xpos[body]
            moved_rel = moved_world = 0.0
            with_hand = False
            if motion is not None:
                moved_rel = float(np.linalg.norm(relative - motion.objects_before[name]))
                moved_world = float(np.linalg.norm(world - motion.world_before[name]))
                base_moved = float(np.linalg.norm(motion.offset))
                with_hand = base_moved > MOVED_WITH_HAND_M and moved_rel < MOVED_WITH_HAND_M
            states.append(ObjectState(name, world.tolist(), relative.tolist(), moved_rel, moved_world, with_hand))
        return states

    def coupling_error(self) -> dict[str, float]:
        return {f.follower: f.error for f in self.fits if not f.exact}


def real_time_factor(sim_seconds: float, wall_seconds: float) -> float:
    return sim_seconds / wall_seconds if wall_seconds > 0 else math.nan
