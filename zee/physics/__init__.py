"""A hand in MuJoCo physics: the model built from the URDF, scene files, the simulation and offscreen pictures."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering without a display; must precede `import mujoco`
