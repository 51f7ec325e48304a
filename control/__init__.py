"""Pure computation on arrays: kinematics, Kriging, error map, joint loop, calibration. No I/O.

Modules: rotations (KUKA A,B,C / URDF rpy), kinematics (Pinocchio FK, Jacobian, IK, perturbed
robot), kriging (DACE universal Kriging), error_map (Cartesian -> joint error), joint_loop
(coarse + PD grating loop), joint_plant (servo plant model for tests and the twin),
grating_cal (counts per degree), compensation (planner + Compensator: targets in, increments
out). The only file access is in the documented save/load functions, which take a path.
"""
