"""Pure computation on arrays: kinematics, Kriging, error map, joint loop, calibration. No I/O."""
