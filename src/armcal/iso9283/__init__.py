"""ISO 9283 pose accuracy and repeatability: the evaluation of attained poses
(:mod:`~armcal.iso9283.evaluation`), the cube test as a program for a real arm
(:mod:`~armcal.iso9283.program`), the pairing of a measured campaign with that program
(:mod:`~armcal.iso9283.measured`) and the test played on a virtual arm
(:mod:`~armcal.iso9283.virtual`)."""

from armcal.iso9283.evaluation import (
    COMMAND_COLUMNS,
    POSITION_COLUMNS,
    PoseCharacteristics,
    check_cycles,
    format_report,
    iso9283_report,
    pose_characteristics,
    read_cycles,
    report_to_dict,
    rpy_deg,
)
from armcal.iso9283.measured import cycles_from_measurements, read_program
from armcal.iso9283.program import PLANE_CORNER_FRACTION, PROGRAM_COLUMNS, CubeProgram, CubeSettings, check_program, cube_poses, cube_program, program_table
from armcal.iso9283.virtual import JOINT_REPEATABILITY_DEG, compensated_joints, cube_test, truth_frames

__all__ = [
    "POSITION_COLUMNS",
    "COMMAND_COLUMNS",
    "PROGRAM_COLUMNS",
    "PLANE_CORNER_FRACTION",
    "JOINT_REPEATABILITY_DEG",
    "PoseCharacteristics",
    "CubeSettings",
    "CubeProgram",
    "rpy_deg",
    "pose_characteristics",
    "read_cycles",
    "check_cycles",
    "iso9283_report",
    "report_to_dict",
    "format_report",
    "cube_poses",
    "cube_program",
    "program_table",
    "check_program",
    "read_program",
    "cycles_from_measurements",
    "compensated_joints",
    "cube_test",
    "truth_frames",
]
