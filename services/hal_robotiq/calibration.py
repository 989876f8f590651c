"""The map between the URDF knuckle joint and the gripper's position counts (rPR / gPO).

The jaw opening of a Robotiq 2F is linear in its position count over the usable band (:class:`GripperSpec`),
while the tip-to-tip distance of the URDF is not linear in the knuckle angle (a four-bar linkage). So the map
goes through millimetres: knuckle angle → the URDF's tip distance (sampled once from the hand model with the
extractor's exact tip shapes, the same distance the pinch aperture tables use) → count. A pinch asked for
by aperture then closes the real jaws to that aperture. Where the URDF's opening exceeds the stroke, or its
closed pose leaves a gap, the counts saturate at the band's ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zee.model.hand import HandModel

from .registers import GripperSpec

__all__ = ["KnuckleMap"]

SAMPLES = 101


@dataclass(frozen=True)
class KnuckleMap:
    spec: GripperSpec
    angle: np.ndarray  # knuckle angles (rad), increasing from the open limit
    opening_mm: np.ndarray  # tip distance at each, non-increasing

    @classmethod
    def from_model(cls, model: HandModel, spec: GripperSpec) -> KnuckleMap:
        from zee.extraction.geometry import TipGeometry  # the extractor's tip shapes and distance

        if len(model.actuated) != 1 or len(model.fingers) != 2:
            raise ValueError(f"a Robotiq 2F model has one actuated joint and two fingers; this one has "
                             f"{len(model.actuated)} and {len(model.fingers)}")
        joint = model.joint[model.actuated[0]]
        q_open = float(model.open_q[0])
        q_closed = joint.upper if abs(joint.upper - q_open) >= abs(joint.lower - q_open) else joint.lower
        tips = TipGeometry(model, exact=True)
        first, second = (f.name for f in model.fingers)
        angles = np.linspace(q_open, q_closed, SAMPLES)
        opening = []
        for q in angles:
            tips.set_configuration(np.array([q]))
            opening.append(max(tips.distance(first, second).distance, 0.0) * 1e3)
        opening_mm = np.minimum.accumulate(np.array(opening))  # monotone, as the aperture tables are
        if q_closed < q_open:
            angles, opening_mm = angles[::-1], opening_mm[::-1]
        return cls(spec, angles, opening_mm)

    @classmethod
    def linear(cls, spec: GripperSpec, lower: float, upper: float) -> KnuckleMap:
        """The ROS 2 driver's map (open limit ↔ open count, closed limit ↔ closed count), for models without tips."""
        return cls(spec, np.array([lower, upper]), np.array([spec.stroke_mm, 0.0]))

    @property
    def _closing_up(self) -> bool:
        return bool(self.opening_mm[0] >= self.opening_mm[-1])

    def opening_at(self, q: float) -> float:
        o = self.opening_mm if self._closing_up else self.opening_mm[::-1]
        a = self.angle if self._closing_up else self.angle[::-1]
        return float(np.interp(q, a, o))

    def count(self, q: float) -> int:
        """rPR for knuckle angle ``q`` (rounded, inside the usable band)."""
        return round(self.spec.count_of(self.opening_at(q)))

    def angle_of(self, count: float) -> float:
        """Knuckle angle for a measured gPO."""
        mm = self.spec.opening_mm(count)
        # np.interp needs increasing x: opening decreases along the angle table (closing), so flip both.
        return float(np.interp(mm, self.opening_mm[::-1], self.angle[::-1]))

    def mm_per_rad(self) -> float:
        """Mean |d opening / d angle| over the stroke: converts a joint speed limit into jaw speed."""
        span = abs(float(self.angle[-1] - self.angle[0]))
        return abs(float(self.opening_mm[0] - self.opening_mm[-1])) / span if span > 0 else 0.0
