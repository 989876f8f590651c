# parallel_gripper pointing down over a 30 mm box on a table, the jaws either side of it.
# Pinch it (e.g. pinch_tight left_jaw right_jaw to an aperture of 20 mm: the jaws stop at the box), then lift with
#   zee/parallel_gripper/sim/base  {"offset": [0, 0, 0.1]}
hand: parallel_gripper
base: {position: [0.0, 0.0, 0.12], rpy: [3.14159265, 0.0, 0.0]}
table: {size: [0.6, 0.6], friction: 1.0}
objects:
- {name: box, shape: box, size: [0.03, 0.03, 0.03], pose: {position: [0.0, 0.0, 0.015]}, mass: 0.1, friction: 1.0}
