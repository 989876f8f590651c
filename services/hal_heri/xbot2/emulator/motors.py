"""The hand behind the emulated server: HERI II-like position servos with velocity limits, URDF
mimic followers, and objects (blocks) a joint cannot move past. Positions in rad (m for prismatic
joints), velocities per second, efforts in Nm (N), times in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from ..command import CommandMessage, ControlMode
from ..state import JOINT_STATE_COLS
from ..urdf_joints import UrdfJoint


def resolve_mimics(
    joints: Sequence[UrdfJoint], index: dict[str, int]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Flatten mimic chains to (root leader, multiplier, offset); the emulator keeps the
    linear URDF relation (the non-linear HERI coupling lives in the zee hand model)."""
    n = len(joints)
    leader = np.full(n, -1, dtype=np.int64)
    mult = np.ones(n)
    offset = np.zeros(n)
    for i, joint in enumerate(joints):
        m, o, cur, seen = 1.0, 0.0, joint, {joint.name}
        while cur.mimic_joint is not None:
            if cur.mimic_joint not in index:
                raise ValueError(f"joint {cur.name!r} mimics unknown or fixed joint {cur.mimic_joint!r}")
            # q_cur = a·q_next + b and q_i = m·q_cur + o  =>  q_i = (m·a)·q_next + (m·b + o)
            m, o = m * cur.mimic_multiplier, m * cur.mimic_offset + o
            cur = joints[index[cur.mimic_joint]]
            if cur.name in seen:
                raise ValueError(f"mimic loop through joint {cur.name!r}")
            seen.add(cur.name)
        if cur is not joint:
            leader[i], mult[i], offset[i] = index[cur.name], m, o
    return leader, mult, offset


class Motors:
    """Joint state, the references last applied (state columns 7-11) and the control mode per joint."""

    def __init__(
        self,
        joints: Sequence[UrdfJoint],
        blocks: Mapping[str, float],
        *,
        default_stiffness: float,
        default_damping: float,
    ) -> None:
        self.names: list[str] = [j.name for j in joints]
        n = len(joints)
        index = {name: i for i, name in enumerate(self.names)}
        self.default_stiffness = default_stiffness
        self.default_damping = default_damping
        self.lower = np.array([j.lower for j in joints], dtype=float)
        self.upper = np.array([j.upper for j in joints], dtype=float)
        self.vmax = np.array([j.velocity for j in joints], dtype=float)
        self.effmax = np.array([j.effort for j in joints], dtype=float)
        self.viscous = np.array([j.damping for j in joints], dtype=float)
        self.leader, self.mult, self.offset = resolve_mimics(joints, index)
        self.is_mimic = self.leader >= 0
        self.block_pos = np.full(n, np.nan)
        for name, pos in blocks.items():
            if name not in index:
                raise ValueError(f"--block: unknown joint {name!r}")
            if self.is_mimic[index[name]]:
                raise ValueError(f"--block: {name!r} is a mimic joint; block its leader instead")
            self.block_pos[index[name]] = pos

        # Physical state; the hand starts at zero clamped into the limits (some exclude 0).
        self.q = np.clip(np.zeros(n), self.lower, self.upper)
        self.dq = np.zeros(n)
        self.eff = np.zeros(n)
        # Internal servo set-point: slews toward the reference at the velocity limit. The motor
        # follows it unless a limit or an object stops it; the gap is what produces effort.
        self.q_sp = self.q.copy()
        self.q_filt = self.q.copy()
        # A block stops motion toward it from the side the joint starts on.
        self.block_sign = np.where(np.isnan(self.block_pos), 0.0, np.where(self.block_pos >= self.q, 1.0, -1.0))
        # Reference feedback (state columns 7-11) and control mode per joint.
        self.pos_ref = self.q.copy()
        self.vel_ref = np.zeros(n)
        self.eff_ref = np.zeros(n)
        self.stiff = np.full(n, default_stiffness)
        self.damp = np.full(n, default_damping)
        self.mode = np.full(n, int(ControlMode.POSITION), dtype=np.int64)

    def apply(self, msg: CommandMessage) -> None:
        """Take the references of a validated command."""
        # Rows in message order, so a duplicate id is applied twice and the last one wins (§5.5 step 6).
        for row, jid in enumerate(msg.joint_ids):
            i = int(jid)
            p, v, e, k, d = (float(x) for x in msg.pvesd[row])
            self.pos_ref[i], self.vel_ref[i], self.eff_ref[i], self.stiff[i], self.damp[i] = p, v, e, k, d
            self.mode[i] = int(msg.ctrl_mode[row])

    def out_of_limits(self, msg: CommandMessage) -> str | None:
        """The first joint ``msg`` gives a position reference outside its URDF limits, if any."""
        if msg.joints_num == 0:
            return None
        ids = msg.joint_ids.astype(np.int64)
        positional = (msg.ctrl_mode.astype(np.int64) & ControlMode.POSITION) != 0
        refs = msg.pos_ref
        outside = positional & ((refs < self.lower[ids]) | (refs > self.upper[ids]))
        return self.names[int(ids[np.argmax(outside)])] if outside.any() else None

    def hold(self) -> None:
        """Hold every joint where it is: references become the measured position, gains the defaults."""
        self.pos_ref[:] = self.q
        self.q_sp[:] = self.q
        self.q_filt[:] = self.q
        self.vel_ref[:] = 0.0
        self.eff_ref[:] = 0.0
        self.stiff[:] = self.default_stiffness
        self.damp[:] = self.default_damping
        self.mode[:] = int(ControlMode.POSITION)

    def start_filter(self) -> None:
        """The reference filter starts where the motors are."""
        self.q_filt[:] = self.q_sp

    def step(self, dt: float, *, filter_cutoff_hz: float, frozen: bool) -> None:
        """Advance the hand by ``dt`` seconds; ``filter_cutoff_hz`` > 0 low-passes position references,
        ``frozen`` (a latched safety flag) keeps the hand where it is."""
        if dt <= 0.0:
            return
        own = ~self.is_mimic
        mode = self.mode
        position = (mode & ControlMode.POSITION) != 0
        velocity = ((mode & ControlMode.VELOCITY) != 0) & ~position
        if filter_cutoff_hz > 0.0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * filter_cutoff_hz * dt)
            self.q_filt += alpha * (self.pos_ref - self.q_filt)
        else:
            self.q_filt[:] = self.pos_ref
        step_max = self.vmax * dt
        if frozen:
            self.q_sp[:] = self.q
        else:
            target_step = np.where(
                position,
                self.q_filt - self.q_sp,
                np.where(velocity, self.vel_ref * dt, 0.0),
            )
            self.q_sp += np.clip(target_step, -step_max, step_max)
            # Pure velocity control must not wind up a position error beyond the limits.
            self.q_sp = np.where(velocity, np.clip(self.q_sp, self.lower, self.upper), self.q_sp)
            self.q_filt = np.where(position, self.q_filt, self.q_sp)
        q_new = np.clip(self.q_sp, self.lower, self.upper)
        blocked_up = self.block_sign > 0
        blocked_down = self.block_sign < 0
        q_new = np.where(blocked_up, np.minimum(q_new, self.block_pos), q_new)
        q_new = np.where(blocked_down, np.maximum(q_new, self.block_pos), q_new)
        # Mimic followers: linear in their (root) leader, clamped to their own limits.
        followers = np.flatnonzero(self.is_mimic)
        if followers.size:
            lead = self.leader[followers]
            q_new[followers] = np.clip(
                self.mult[followers] * q_new[lead] + self.offset[followers],
                self.lower[followers],
                self.upper[followers],
            )
        dq = (q_new - self.q) / dt
        stiffness = np.where((mode & ControlMode.STIFFNESS) != 0, self.stiff, self.default_stiffness)
        feedforward = np.where((mode & ControlMode.EFFORT) != 0, self.eff_ref, 0.0)
        # Effort of a position servo: stiffness times the gap between set-point and actual
        # position (large only when something stops the motor), plus viscous friction.
        eff = stiffness * (self.q_sp - q_new) + self.viscous * dq + feedforward
        eff = np.clip(eff, -self.effmax, self.effmax)
        self.eff = np.where(own, eff, 0.0)
        self.q = q_new
        self.dq = dq

    def joint_rows(self, *, nan_temperatures: bool) -> npt.NDArray[np.float64]:
        """The (N, 12) joint matrix of a state message (§4.4)."""
        joints = np.empty((len(self.names), JOINT_STATE_COLS))
        joints[:, 0] = self.q
        joints[:, 1] = self.q  # rigid transmission in the emulator: motor side = link side
        joints[:, 2] = self.dq
        joints[:, 3] = self.dq
        joints[:, 4] = self.eff
        joints[:, 5:7] = np.nan if nan_temperatures else 0.0  # never written by zmq_io
        joints[:, 7] = self.pos_ref
        joints[:, 8] = self.vel_ref
        joints[:, 9] = self.eff_ref
        joints[:, 10] = self.stiff
        joints[:, 11] = self.damp
        return joints
