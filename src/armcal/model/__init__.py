"""The robot and its calibrated models: robot files and built-ins, the joint-error features, the geometric model (identified kinematics + base and tool frames, the tracker-base mapping)."""
