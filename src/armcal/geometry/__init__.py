"""Shared geometry that uses nothing else in armcal: rotations and frames, DH kinematics (joint axes per convention written once), the generic damped-least-squares solver, pose-error statistics."""
