"""The hand model (DESIGN §2): URDF + SRDF loading, mimic couplings and expressions, XML with lines, xacro,
ROS packages, input limits."""
