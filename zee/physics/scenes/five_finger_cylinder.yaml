# five_finger beside a standing cylinder (radius 30 mm) on a table: fingers horizontal, palm facing the
# cylinder 2 mm away, thumb up. A power grasp wraps it against the palm; lift with
#   zee/five_finger/sim/base  {"offset": [0, 0, 0.1]}
hand: five_finger
base: {position: [0.0, -0.0445, 0.075], rpy: [0.0, 1.5707963, 0.0]}
table: {size: [0.6, 0.6], friction: 1.0}
objects:
- {name: cylinder, shape: cylinder, size: [0.03, 0.11], pose: {position: [0.065, 0.0, 0.055]}, mass: 0.2,
   friction: 1.0}
