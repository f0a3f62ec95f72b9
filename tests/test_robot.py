"""Robot files: built-ins against published DH tables, TOML round trip, readable errors."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from armcal.errors import ArmcalError, RobotFileError
from armcal.geometry.kinematics import forward_kinematics_naive
from armcal.model.robot import Frame, Joint, Robot, builtin_robots, load_robot, parse_robot, robot_to_toml, save_robot

# Published standard-DH tables (Universal Robots "DH parameters" support page), mm / deg.
UR_PUBLISHED = {
    "ur5e": {"d": (162.5, 0, 0, 133.3, 99.7, 99.6), "a": (0, -425.0, -392.2, 0, 0, 0)},
    "ur10": {"d": (127.3, 0, 0, 163.941, 115.7, 92.2), "a": (0, -612.0, -572.3, 0, 0, 0)},
}
UR_ALPHA = (90.0, 0.0, 0.0, 90.0, -90.0, 0.0)

# Table 1 of the paper: link length a, link offset d, twist alpha, joint offset theta.
TX2_90L = {
    "a": (50, 500, 0, 0, 0, 0),
    "d": (0, 0, 50, 550, 0, 100),
    "alpha": (-90, 0, 90, -90, 90, 0),
    "theta": (0, -90, 90, 0, 0, 0),
}


def _robot_text() -> str:
    """A valid six-joint robot file (joint i: a = 10 i mm, d = 5 i mm, alpha = 90°)."""
    joints = []
    for i in range(6):
        joints.append(f"[[joint]]\na = {10.0 * i}\nalpha = 90.0\nd = {5.0 * i}\ntheta = 0.0\nmin = -170.0\nmax = 170.0\n")
    return 'name = "test_arm"\nconvention = "standard"\n\n' + "\n".join(joints)


def _custom_robot() -> Robot:
    rng = np.random.default_rng(0)
    joints = tuple(
        Joint(
            a=float(rng.uniform(-500, 500)),
            alpha=float(rng.uniform(-180, 180)),
            d=float(rng.uniform(-500, 500)),
            theta=float(rng.uniform(-180, 180)),
            beta=float(rng.uniform(-1, 1)) if i in (1, 2) else 0.0,
            min=-float(rng.uniform(90, 360)),
            max=float(rng.uniform(90, 360)),
        )
        for i in range(6)
    )
    return Robot(
        name="custom_arm",
        joints=joints,
        convention="modified",
        tool=Frame((0.1, -2.25, 180.3333333333333), (1.0 / 3.0, -45.0, 170.1)),
        base=Frame((1500.123456789, -20.0, 3.0e-7), (0.0, 0.5, -179.9)),
    )


# ----------------------------------------------------------------- built-ins


def test_every_builtin_loads_and_is_a_six_or_seven_axis_arm():
    names = builtin_robots()
    assert {"staubli_tx2_90l", "ur5e", "ur10", "franka_panda", "kuka_iiwa14_r820", "barrett_wam", "staubli_tx2_90l_track"} <= set(names)
    for name in names:
        robot = load_robot(name)
        n = robot.n_joints
        assert robot.name == name
        assert n in (6, 7)
        assert robot.convention in ("standard", "modified")
        dh = robot.dh_table()
        assert dh.shape == (n, 5) and dh.dtype == torch.float64 and torch.isfinite(dh).all()
        lim = robot.limits()
        assert lim.shape == (n, 2) and (lim[:, 0] < lim[:, 1]).all()
        assert torch.isfinite(robot.fk(np.zeros(n))).all()
        assert parse_robot(robot_to_toml(robot), name) == robot


def test_staubli_tx2_90l_equals_table_1_exactly():
    robot = load_robot("staubli_tx2_90l")
    assert robot.convention == "standard"
    for key, values in TX2_90L.items():
        assert tuple(getattr(j, key) for j in robot.joints) == tuple(float(v) for v in values), key
    assert all(j.beta == 0.0 for j in robot.joints)
    dh = robot.dh_table().numpy()
    np.testing.assert_array_equal(dh[:, 0], TX2_90L["a"])
    np.testing.assert_array_equal(dh[:, 2], TX2_90L["d"])
    np.testing.assert_allclose(dh[:, 1], np.radians(TX2_90L["alpha"]), rtol=1e-15)
    np.testing.assert_allclose(dh[:, 3], np.radians(TX2_90L["theta"]), rtol=1e-15)


@pytest.mark.parametrize("name", sorted(UR_PUBLISHED))
def test_ur_published_dh_values(name):
    robot = load_robot(name)
    assert robot.convention == "standard"
    assert tuple(j.d for j in robot.joints) == UR_PUBLISHED[name]["d"]
    assert tuple(j.a for j in robot.joints) == UR_PUBLISHED[name]["a"]
    assert tuple(j.alpha for j in robot.joints) == UR_ALPHA
    assert all(j.theta == 0.0 and j.beta == 0.0 for j in robot.joints)


@pytest.mark.parametrize("name", ["ur3e", "ur5", "ur5e", "ur10", "ur10e"])
def test_ur_parallel_links(name):
    assert load_robot(name).parallel_links() == [1, 2]


def test_tx2_90l_parallel_links():
    assert load_robot("staubli_tx2_90l").parallel_links() == [1]


def test_parallel_links_tolerance_and_near_180():
    robot = load_robot("ur5e")
    joints = list(robot.joints)
    joints[0] = replace(joints[0], alpha=178.0)  # nearly anti-parallel: still ill-conditioned
    joints[3] = replace(joints[3], alpha=4.0)
    bent = replace(robot, joints=tuple(joints))
    assert bent.parallel_links() == [0, 1, 2, 3]
    assert bent.parallel_links(tol_deg=1.0) == [1, 2]


# ----------------------------------------------------------------- frames and tables


@pytest.mark.parametrize(
    "xyz, rpy",
    [
        ((0.0, 0.0, 109.0), (0.0, 0.0, 0.0)),
        ((12.5, -3.0, 250.0), (10.0, -20.0, 30.0)),
        ((-1000.0, 2000.0, 0.5), (-170.0, 80.0, 179.0)),
        ((1.0, 2.0, 3.0), (30.0, 90.0, 10.0)),  # pitch 90°: a tool tilted sideways
    ],
)
def test_frame_matrix_round_trip(xyz, rpy):
    T = Frame(xyz, rpy).matrix()
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("xyz", rpy, degrees=True).as_matrix(), atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3], xyz)
    back = Frame.from_matrix(T)
    np.testing.assert_allclose(back.matrix(), T, atol=1e-12)
    np.testing.assert_array_equal(back.xyz, xyz)
    if abs(rpy[1]) < 89.0:
        np.testing.assert_allclose(back.rpy, rpy, atol=1e-11)


def test_frame_identity():
    assert Frame().is_identity()
    np.testing.assert_array_equal(Frame().matrix(), np.eye(4))
    assert not Frame((0.0, 0.0, 1e-9)).is_identity()


@pytest.mark.parametrize("name", ["staubli_tx2_90l", "ur5e", "ur10"])
def test_with_dh_table_of_own_table_is_identity(name):
    robot = load_robot(name)
    assert robot.with_dh_table(robot.dh_table()) == robot
    assert robot.with_dh_table(robot.dh_table().numpy()) == robot


def test_with_dh_table_of_custom_robot_is_identity_to_rounding():
    robot = _custom_robot()
    again = robot.with_dh_table(robot.dh_table())
    for j0, j1 in zip(robot.joints, again.joints):
        for key in ("a", "alpha", "d", "theta", "beta", "min", "max"):
            assert getattr(j1, key) == pytest.approx(getattr(j0, key), rel=1e-15, abs=1e-13)
    assert again.tool == robot.tool and again.base == robot.base and again.convention == robot.convention


def test_dh_table_units_and_columns():
    robot = _custom_robot()
    dh = robot.dh_table().numpy()
    for row, j in zip(dh, robot.joints):
        np.testing.assert_allclose(row, [j.a, math.radians(j.alpha), j.d, math.radians(j.theta), math.radians(j.beta)], rtol=1e-15)
    np.testing.assert_allclose(robot.limits(), np.radians([[j.min, j.max] for j in robot.joints]), rtol=1e-15)


def test_robot_fk_composes_base_chain_and_tool():
    robot = _custom_robot()
    rng = np.random.default_rng(1)
    q = rng.uniform(-2, 2, size=(4, 6))
    ref = forward_kinematics_naive(q, robot.dh_table().numpy(), "modified", base=robot.base_matrix(), tool=robot.tool_matrix())
    np.testing.assert_allclose(robot.fk(q).numpy(), ref, atol=1e-9)
    bare = forward_kinematics_naive(q, robot.dh_table().numpy(), "modified")
    np.testing.assert_allclose(robot.fk(q, base=False, tool=False).numpy(), bare, atol=1e-9)


# ----------------------------------------------------------------- TOML round trip


@pytest.mark.parametrize("make", [_custom_robot, lambda: load_robot("staubli_tx2_90l"), lambda: load_robot("ur10")], ids=["custom", "tx2", "ur10"])
def test_robot_to_toml_round_trip_is_exact(make):
    robot = make()
    text = robot_to_toml(robot, header="written by a test\nsecond line")
    assert text.startswith("# written by a test\n# second line\n")
    again = parse_robot(text)
    assert again == robot  # dataclass equality: every float bit-identical


def test_save_and_load_robot_file_and_model_directory(tmp_path):
    robot = _custom_robot()
    path = tmp_path / "arm.toml"
    save_robot(robot, path)
    assert load_robot(path) == robot
    assert load_robot(str(path)) == robot
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    save_robot(robot, model_dir / "robot.toml")
    assert load_robot(model_dir) == robot
    assert load_robot(robot) is robot


def test_name_defaults_to_file_stem(tmp_path):
    text = _robot_text().replace('name = "test_arm"\n', "")
    path = tmp_path / "my_arm.toml"
    path.write_text(text)
    assert load_robot(path).name == "my_arm"


def test_beta_and_defaults_are_parsed():
    text = _robot_text().replace("[[joint]]\na = 10.0\n", "[[joint]]\nbeta = 0.25\na = 10.0\n", 1)
    robot = parse_robot(text)
    assert robot.joints[1].beta == 0.25
    assert robot.joints[0].beta == 0.0
    minimal = "\n".join(["[[joint]]\na = 1\nalpha = 2\nd = 3\n"] * 6)
    r = parse_robot(minimal)
    assert r.convention == "standard" and r.tool.is_identity() and r.base.is_identity()
    assert r.joints[0] == Joint(a=1.0, alpha=2.0, d=3.0, theta=0.0, beta=0.0, min=-360.0, max=360.0)


# ----------------------------------------------------------------- bad files


def _replace_first(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


BAD_FILES = {
    "invalid-toml": (lambda t: t + "\n[[joint]\n", "not valid TOML"),
    "one-joint": (lambda t: t[: t.index("[[joint]]", t.index("[[joint]]") + 1)], "expected 2 to 12 [[joint]] tables (one per joint, base to flange), found 1"),
    "thirteen-joints": (lambda t: t + 7 * t[t.index("[[joint]]"):], "expected 2 to 12 [[joint]] tables (one per joint, base to flange), found 48"),
    "bad-type": (lambda t: _replace_first(t, "a = 0.0\n", 'a = 0.0\ntype = "linear"\n'), 'joint 1: type must be "revolute" or "prismatic", found \'linear\''),
    "prismatic-no-stroke": (lambda t: _replace_first(t.replace("min = -170.0\n", "", 1), "a = 0.0\n", 'a = 0.0\ntype = "prismatic"\n'), "joint 1: a prismatic joint needs its stroke: min and max in mm"),
    "home-count": (lambda t: t.replace('name = "test_arm"', 'name = "test_arm"\nhome = [0, 0, 0, 0, 0, 0, 0]'), "home must be a list of 6 joint values"),
    "missing-a": (lambda t: _replace_first(t, "a = 0.0\n", ""), "joint 1: missing 'a'"),
    "non-numeric": (lambda t: _replace_first(t, "d = 5.0", 'd = "five"'), "joint 2: 'd' must be a finite number"),
    "nan": (lambda t: _replace_first(t, "alpha = 90.0", "alpha = nan"), "'alpha' must be a finite number"),
    "inf": (lambda t: _replace_first(t, "d = 5.0", "d = inf"), "'d' must be a finite number"),
    "bool": (lambda t: _replace_first(t, "d = 5.0", "d = true"), "'d' must be a finite number"),
    "min-ge-max": (lambda t: _replace_first(t, "max = 170.0", "max = -170.0"), "min (-170.0) must be below max (-170.0)"),
    "unknown-top-key": (lambda t: "speed = 3\n" + t, "unknown key(s) speed"),
    "unknown-joint-key": (lambda t: _replace_first(t, "theta = 0.0", "theta = 0.0\noffset = 1.0"), "joint 1: unknown key(s) offset"),
    "bad-convention": (lambda t: t.replace('convention = "standard"', 'convention = "craig"'), "convention must be one of standard, modified"),
    "tool-unknown-key": (lambda t: t + "\n[tool]\nxyz = [0, 0, 1]\nquat = [1, 0, 0, 0]\n", "[tool]: unknown key(s) quat"),
    "base-rpy-nan": (lambda t: t + "\n[base]\nrpy = [0, nan, 0]\n", "[base].rpy: expected three finite numbers"),
    "empty-name": (lambda t: t.replace('name = "test_arm"', 'name = ""'), "name must be a non-empty string"),
    "unknown-family": (lambda t: t.replace('name = "test_arm"', 'name = "test_arm"\nconfiguration = "kuka"'), "configuration 'kuka' is not a family armcal knows (staubli, ur)"),
}


@pytest.mark.parametrize("key", list(BAD_FILES))
def test_bad_robot_files_raise_with_a_helpful_message(key):
    mutate, message = BAD_FILES[key]
    with pytest.raises(RobotFileError) as info:
        parse_robot(mutate(_robot_text()), "arm.toml")
    text = str(info.value)
    assert text.startswith("arm.toml")
    assert message in text
    assert "\n" not in text


def test_tool_xyz_of_length_two_raises():
    text = _robot_text() + "\n[tool]\nxyz = [1.0, 2.0]\nrpy = [0.0, 0.0, 0.0]\n"
    with pytest.raises(RobotFileError, match=r"\[tool\]\.xyz: expected three finite numbers, found \[1\.0, 2\.0\]"):
        parse_robot(text, "arm.toml")


def test_robot_file_error_is_an_armcal_value_error():
    with pytest.raises(ArmcalError):
        parse_robot("not toml = = =")
    with pytest.raises(ValueError):
        parse_robot("not toml = = =")


def test_joint_entries_that_are_not_tables_raise_robot_file_error():
    with pytest.raises(RobotFileError):
        parse_robot("joint = [1, 2, 3, 4, 5, 6]\n", "arm.toml")


@pytest.mark.parametrize("name", ['arm "left"', "C:\\arms\\left"])
def test_robot_to_toml_escapes_the_name(name):
    robot = replace(load_robot("ur5e"), name=name)
    assert parse_robot(robot_to_toml(robot)).name == name


def test_load_robot_of_a_missing_path_names_the_builtins(tmp_path):
    with pytest.raises(RobotFileError) as info:
        load_robot(tmp_path / "nope.toml")
    assert "nope.toml" in str(info.value) and "ur5e" in str(info.value)
    with pytest.raises(RobotFileError):
        load_robot("ur5f")


def test_load_robot_of_a_directory_without_robot_toml(tmp_path):
    with pytest.raises(RobotFileError, match="model directory"):
        load_robot(tmp_path)


def test_load_robot_reports_the_file_in_parse_errors(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(_robot_text().replace("max = 170.0", "max = -200.0", 1))
    with pytest.raises(RobotFileError, match=r"broken\.toml: joint 1: min"):
        load_robot(path)
    path.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(RobotFileError, match="broken.toml"):
        load_robot(path)
