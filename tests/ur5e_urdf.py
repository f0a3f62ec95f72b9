"""A UR5e URDF written from Universal Robots' published ROS description (a test fixture).

Source: ``ur_description`` (github.com/UniversalRobots/Universal_Robots_ROS2_Description),
``urdf/ur_macro.xacro`` (included by ``urdf/ur.urdf.xacro``) for the chain's structure — the
fixed joints ``base_link-base_link_inertia`` (rpy 0 0 π: base_link is REP-103 aligned, the
controller's frames have X+ backwards), ``base_link-base_fixed_joint`` to ``base`` (rpy 0 0 π),
``wrist_3-flange`` (rpy 0 −π/2 −π/2) and ``flange-tool0`` (rpy π/2 0 π/2) — and
``config/ur5e/default_kinematics.yaml`` for the six joint origins (m, rad):

    shoulder:  xyz (0, 0, 0.1625)       rpy (0, 0, 0)
    upper_arm: xyz (0, 0, 0)            rpy (π/2, 0, 0)
    forearm:   xyz (-0.425, 0, 0)       rpy (0, 0, 0)
    wrist_1:   xyz (-0.3922, 0, 0.1333) rpy (0, 0, 0)
    wrist_2:   xyz (0, -0.0997, 0)      rpy (π/2, 0, 0)
    wrist_3:   xyz (0, 0.0996, 0)       rpy (π/2, π, π)

The published yaml writes π/2 as 1.570796327 and carries z terms of about −2.04e-11 m on wrist_2
and wrist_3 (rounding of the DH → URDF conversion that generated it); they move the tool by
~1e-7 mm, so the fixture writes the exact values to compare FK with the DH table at 1e-9 mm.
Joint limits from ``config/ur5e/joint_limits.yaml``: ±2π, the elbow ±π.
"""

from __future__ import annotations

import math

PI = repr(math.pi)
HALF = repr(math.pi / 2)
KINEMATICS = {  # ur5e default_kinematics.yaml (m, rad), π/2 exact
    "shoulder": ("0 0 0.1625", "0 0 0"),
    "upper_arm": ("0 0 0", f"{HALF} 0 0"),
    "forearm": ("-0.425 0 0", "0 0 0"),
    "wrist_1": ("-0.3922 0 0.1333", "0 0 0"),
    "wrist_2": ("0 -0.0997 0", f"{HALF} 0 0"),
    "wrist_3": ("0 0.0996 0", f"{HALF} {PI} {PI}"),
}
JOINTS = [  # (joint, parent, child, kinematics entry, limit rad)
    ("shoulder_pan_joint", "base_link_inertia", "shoulder_link", "shoulder", 2 * math.pi),
    ("shoulder_lift_joint", "shoulder_link", "upper_arm_link", "upper_arm", 2 * math.pi),
    ("elbow_joint", "upper_arm_link", "forearm_link", "forearm", math.pi),
    ("wrist_1_joint", "forearm_link", "wrist_1_link", "wrist_1", 2 * math.pi),
    ("wrist_2_joint", "wrist_1_link", "wrist_2_link", "wrist_2", 2 * math.pi),
    ("wrist_3_joint", "wrist_2_link", "wrist_3_link", "wrist_3", 2 * math.pi),
]
JOINT_NAMES = [j[0] for j in JOINTS]
LINK_NAMES = ["base_link", "base_link_inertia", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
              "wrist_3_link", "base", "flange", "tool0"]


def ur5e_urdf(limits: bool = True) -> str:
    """The URDF text (links without visuals: the kinematics are what is compared)."""
    lines = ['<?xml version="1.0"?>', '<robot name="ur5e">']
    lines += [f'  <link name="{ln}"/>' for ln in LINK_NAMES]
    lines += [
        '  <joint name="base_link-base_link_inertia" type="fixed">',
        '    <parent link="base_link"/>', '    <child link="base_link_inertia"/>', f'    <origin xyz="0 0 0" rpy="0 0 {PI}"/>', "  </joint>",
    ]
    for name, parent, child, key, lim in JOINTS:
        xyz, rpy = KINEMATICS[key]
        lines += [
            f'  <joint name="{name}" type="revolute">', f'    <parent link="{parent}"/>', f'    <child link="{child}"/>',
            f'    <origin xyz="{xyz}" rpy="{rpy}"/>', '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{-lim!r}" upper="{lim!r}" effort="150.0" velocity="3.14"/>' if limits else "", "  </joint>",
        ]
    lines += [
        '  <joint name="base_link-base_fixed_joint" type="fixed">',
        f'    <origin xyz="0 0 0" rpy="0 0 {PI}"/>', '    <parent link="base_link"/>', '    <child link="base"/>', "  </joint>",
        '  <joint name="wrist_3-flange" type="fixed">',
        '    <parent link="wrist_3_link"/>', '    <child link="flange"/>', f'    <origin xyz="0 0 0" rpy="0 {-math.pi / 2!r} {-math.pi / 2!r}"/>', "  </joint>",
        '  <joint name="flange-tool0" type="fixed">',
        '    <!-- default toolframe - X+ left, Y+ up, Z+ front -->',
        f'    <origin xyz="0 0 0" rpy="{HALF} 0 {HALF}"/>', '    <parent link="flange"/>', '    <child link="tool0"/>', "  </joint>",
        "</robot>",
    ]
    return "\n".join(ln for ln in lines if ln) + "\n"
