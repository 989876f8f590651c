"""The joint map between a hand model and one connected XBot2 server: which XBot2 rows are the HAL's
motors, which are the other joints (and which of those the model couples to the motors), and the
limits that hold on both sides."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from zee.hal import JointLimit
from zee.model.hand import HandModel

from .xbot2.client import XBot2Client
from .xbot2.errors import XBot2ProtocolError
from .xbot2.urdf_joints import UrdfError, parse_urdf_joints

log = logging.getLogger("zee.hal_heri")


class MissingJoints(XBot2ProtocolError):
    """joint_names does not contain every actuated joint of the hand model."""


@dataclass
class Link:
    """One connected server: a started client and the joint map read from it."""

    client: XBot2Client
    motor_ids: npt.NDArray[np.intp]  # XBot2 row/id of each actuated joint, in HAL joint order
    extra_names: tuple[str, ...]  # every other XBot2 joint
    extra_ids: npt.NDArray[np.intp]
    extra_model: npt.NDArray[np.intp]  # per extra joint: index in HandModel.joints when it is a mimic, else -1
    lower: npt.NDArray[np.float64]  # effective limits: model ∩ the server's URDF
    upper: npt.NDArray[np.float64]
    has_mimic: bool = field(init=False)

    def __post_init__(self) -> None:
        self.has_mimic = bool(np.any(self.extra_model >= 0))


def joint_limits(model: HandModel) -> list[JointLimit]:
    """The limits of the model's actuated joints, as the HAL base takes them."""
    out = []
    for name in model.actuated:
        j = model.joint[name]
        # URDF writes 0 for "no limit" often enough; JointLimit wants > 0, and inf means none.
        velocity = j.velocity if j.velocity > 0 and math.isfinite(j.velocity) else math.inf
        effort = j.effort if j.effort > 0 and math.isfinite(j.effort) else math.inf
        out.append(JointLimit(name, j.lower, j.upper, velocity, effort))
    return out


def map_joints(
    client: XBot2Client,
    model: HandModel,
    lower: npt.NDArray[np.float64],
    upper: npt.NDArray[np.float64],
    hand: str,
) -> Link:
    """The link to a started ``client``; ``lower``/``upper`` are the model's limits of its actuated joints
    (in ``model.actuated`` order). Raises :class:`MissingJoints` when the server lacks one of them."""
    motors = tuple(model.actuated)
    names = client.joint_names
    index = {n: i for i, n in enumerate(names)}
    model_index = {j.name: i for i, j in enumerate(model.joints)}
    missing = [n for n in motors if n not in index]
    if missing:
        raise MissingJoints(f"joint_names lacks the actuated joints {missing} (it has {list(names)})")
    motor_ids = np.array([index[n] for n in motors], dtype=np.intp)
    extra = tuple(n for n in names if n not in set(motors))
    extra_ids = np.array([index[n] for n in extra], dtype=np.intp)
    extra_model = np.array(
        [model_index[n] if n in model_index and model.joints[model_index[n]].kind == "mimic" else -1 for n in extra],
        dtype=np.intp,
    )
    lower, upper = lower.copy(), upper.copy()
    if client.urdf.strip():
        # The server's own URDF may be stricter than the description zee was given: never send a
        # reference the robot itself would consider out of range.
        try:
            served = {j.name: j for j in parse_urdf_joints(client.urdf)}
        except UrdfError as exc:
            log.warning("%s: ignoring the server's URDF: %s", hand, exc)
            served = {}
        for k, name in enumerate(motors):
            j = served.get(name)
            if j is None or not (math.isfinite(j.lower) and math.isfinite(j.upper)):
                continue
            lo, hi = max(lower[k], j.lower), min(upper[k], j.upper)
            if lo > hi:
                log.warning("%s: %s limits of the server's URDF do not overlap the model's", hand, name)
                continue
            if (lo, hi) != (lower[k], upper[k]):
                log.warning("%s: %s clamped to the server's URDF limits [%g, %g]", hand, name, lo, hi)
            lower[k], upper[k] = lo, hi
    return Link(client, motor_ids, extra, extra_ids, extra_model, lower, upper)
