"""Extraction of a hand's primitive grasping actions (DESIGN §3): tip geometry, clearance, pinch search, joint
roles, self-collision, the extraction itself, and custom actions validated against it."""
