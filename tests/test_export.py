"""Exports: URDF (checked with standard parsers), robot TOML, standalone TorchScript, ``armcal export``."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from dataclasses import replace

import numpy as np
import pytest
import torch

from armcal.calibrator import Calibrator, load
from armcal.cli import main as armcal
from armcal.export import FILE_NAMES, export_robot_toml, export_torchscript, to_urdf, urdf_joint_origins, write_urdf
from armcal.model.geometric import GeometricModel
from armcal.geometry.kinematics import forward_kinematics_naive
from armcal.model.robot import Joint, Robot, load_robot, robot_to_toml
from armcal.geometry.rotations import pose_from_xyz_rpy
from armcal.simulate import sample_joints, simulate

yourdfpy = pytest.importorskip("yourdfpy")
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")


def _modified_robot() -> Robot:
    """A six-axis arm in modified (Craig) DH with offsets everywhere and a beta on link 2."""
    rows = [(0.0, 0.0, 400.0, 5.0, 0.0), (150.0, -90.0, 0.0, -90.0, 0.0), (600.0, 0.0, 0.0, 3.0, 0.4), (120.0, -90.0, 640.0, 0.0, 0.0), (0.0, 90.0, 0.0, -2.0, 0.0), (0.0, -90.0, 0.0, 180.0, 0.0)]
    joints = tuple(Joint(a=a, alpha=al, d=d, theta=th, beta=be, min=-170.0, max=170.0) for a, al, d, th, be in rows)
    return Robot("test_modified", joints, convention="modified")


def _with_beta(robot: Robot) -> Robot:
    dh = robot.dh_table().numpy().copy()
    dh[1, 4] = math.radians(0.25)
    dh[:, 3] += np.radians([0.5, -1.0, 2.0, 0.0, 1.5, -3.0])
    dh[:, 0] += [0.1, -0.2, 0.05, 0.0, 0.0, 0.0]
    return robot.with_dh_table(dh)


def _model(robot: Robot) -> GeometricModel:
    tool = pose_from_xyz_rpy([2.0, -3.0, 125.0], [0.3, -0.2, 1.1]).numpy()
    base = pose_from_xyz_rpy([2500.0, -800.0, -300.0], [0.02, -0.01, 2.0]).numpy()
    return GeometricModel(robot, {"s1": base, "s2": np.eye(4)}, {"probe": tool, "other": np.eye(4)})


ROBOTS = {"standard": lambda: _with_beta(load_robot("staubli_tx2_90l")), "modified": _modified_robot}


@pytest.mark.parametrize("convention", list(ROBOTS))
def test_urdf_origins_reproduce_the_dh_chain(convention):
    robot = ROBOTS[convention]()
    dh = robot.dh_table().numpy()
    origins, flange = urdf_joint_origins(dh, robot.convention)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-3, 3, (5, 6)):
        T = np.eye(4)
        for O, qi in zip(origins, q):
            c, s = math.cos(qi), math.sin(qi)
            Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            T = T @ O @ Rz
        np.testing.assert_allclose(T @ flange, forward_kinematics_naive(q, dh, robot.convention), atol=1e-9)


@pytest.mark.parametrize("convention", list(ROBOTS))
def test_urdf_fk_matches_the_model(tmp_path, convention):
    geo = _model(ROBOTS[convention]())
    path = write_urdf(geo, tmp_path / "robot.urdf", "probe")
    urdf = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    assert urdf.actuated_joint_names == [f"joint_{i}" for i in range(1, 7)]
    q = sample_joints(geo.robot, 20, np.random.default_rng(1))
    T = geo.base_target(q, ["probe"] * len(q)).numpy()
    for qi, Ti in zip(q, T):
        urdf.update_cfg(qi)
        Tu = urdf.get_transform("tool0", urdf.base_link)
        assert np.abs(Tu[:3, 3] * 1000.0 - Ti[:3, 3]).max() < 1e-6  # mm
        assert np.abs(Tu[:3, :3] - Ti[:3, :3]).max() < 1e-9
    # limits in rad, straight from the robot
    lim = geo.robot.limits()
    j1 = urdf.joint_map["joint_1"]
    assert j1.limit.lower == pytest.approx(lim[0, 0]) and j1.limit.upper == pytest.approx(lim[0, 1])
    np.testing.assert_allclose(j1.axis, [0, 0, 1])


def test_urdf_world_link_and_second_parser(tmp_path):
    geo = _model(ROBOTS["standard"]())
    text = to_urdf(geo, "probe", session="s1", name="my arm")
    path = tmp_path / "w.urdf"
    path.write_text(text)
    urdf = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    assert urdf.base_link == "world"
    q = sample_joints(geo.robot, 5, np.random.default_rng(2))
    P, R = geo.pose(q, ["s1"] * len(q), ["probe"] * len(q))
    for i, qi in enumerate(q):
        urdf.update_cfg(qi)
        Tu = urdf.get_transform("tool0", "world")
        assert np.abs(Tu[:3, 3] * 1000.0 - P[i]).max() < 1e-6
    import urdf_parser_py.urdf as upp  # the ROS parser, a test dependency: never skipped

    r = upp.URDF.from_xml_string(text.encode())
    assert r.name == "my_arm"
    assert [j.name for j in r.joints if j.type == "revolute"] == [f"joint_{i}" for i in range(1, 7)]
    assert "residual networks are not in this file" in text


def test_urdf_of_a_robot_uses_its_own_tool():
    robot = replace(load_robot("ur5e"), tool=replace(load_robot("ur5e").tool, xyz=(0.0, 0.0, 50.0)))
    text = to_urdf(robot)
    assert "<origin xyz=\"0 0 0.05\"" in text


def test_robot_toml_export_round_trips(tmp_path):
    geo = _model(ROBOTS["standard"]())
    p = export_robot_toml(geo, tmp_path / "r.toml", session="s1", target="probe")
    back = load_robot(p)
    torch.testing.assert_close(back.dh_table(), geo.robot.dh_table(), atol=1e-12, rtol=0)
    np.testing.assert_allclose(back.tool_matrix(), geo.tools["probe"], atol=1e-12)
    np.testing.assert_allclose(back.base_matrix(), geo.bases["s1"], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# TorchScript


@pytest.fixture(scope="module")
def campaign():
    robot = load_robot("staubli_tx2_90l")
    meas, truth = simulate(robot, "realistic", 300, seed=4)
    return robot, meas


@pytest.fixture(scope="module")
def hybrid(campaign):
    robot, meas = campaign
    params = {"max_epochs": 2, "hidden_pos": [32, 16], "hidden_rot": [32, 16], "batch_size": 64}
    return Calibrator(robot, method="hybrid", params=params, identification={"joint_errors": "none"}, keep_better=False).fit(meas)


def test_torchscript_equals_forward_base(tmp_path, hybrid, campaign):
    robot, _ = campaign
    assert hybrid.kept_["position"] == "network" and hybrid.kept_["orientation"] == "network"
    p = export_torchscript(hybrid, tmp_path / "m.pt")
    module = torch.jit.load(str(p))
    q = torch.as_tensor(sample_joints(robot, 64, np.random.default_rng(5)))
    q[0, 0] = 3.5  # outside the trained arc of joint 1: the corrections fade there
    with torch.no_grad():
        ref = hybrid.forward_base(q)
    out = module(q)
    assert out.dtype == torch.float64 and out.shape == (64, 4, 4)
    torch.testing.assert_close(out, ref, atol=1e-9, rtol=0)
    torch.testing.assert_close(module(q[:1]), ref[:1], atol=1e-9, rtol=0)  # any batch size
    # in the tracker frame of a session
    s = next(iter(hybrid.geometric_.bases))
    m2 = torch.jit.load(str(export_torchscript(hybrid, tmp_path / "m2.pt", session=s)))
    B = hybrid.geometric_.base_matrices(s, 64)
    torch.testing.assert_close(m2(q), B @ ref, atol=1e-8, rtol=0)


@pytest.mark.parametrize("joint_errors", ["harmonics", "all"])
def test_torchscript_geometric_model_with_joint_errors(tmp_path, campaign, joint_errors):
    robot, meas = campaign
    cal = Calibrator(robot, method="lm", identification={"joint_errors": joint_errors}).fit(meas)
    assert getattr(cal.geometric_, "joints", None) is not None
    module = torch.jit.load(str(export_torchscript(cal, tmp_path / "lm.pt")))
    q = torch.as_tensor(sample_joints(robot, 32, np.random.default_rng(6)))
    with torch.no_grad():
        torch.testing.assert_close(module(q), cal.forward_base(q), atol=1e-9, rtol=0)


def test_torchscript_runs_without_armcal(tmp_path, hybrid, campaign):
    robot, _ = campaign
    p = export_torchscript(hybrid, tmp_path / "m.pt")
    q = sample_joints(robot, 16, np.random.default_rng(7))
    with torch.no_grad():
        ref = hybrid.forward_base(torch.as_tensor(q)).numpy()
    np.save(tmp_path / "q.npy", q)
    code = textwrap.dedent(
        f"""
        import sys, numpy as np, torch
        m = torch.jit.load({str(p)!r})
        T = m(torch.as_tensor(np.load({str(tmp_path / 'q.npy')!r}))).numpy()
        np.save({str(tmp_path / 'T.npy')!r}, T)
        assert not any(k == "armcal" or k.startswith("armcal.") for k in sys.modules), "armcal was imported"
        """
    )
    r = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(np.load(tmp_path / "T.npy"), ref, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Command line


def test_cli_export(tmp_path, hybrid, capsys):
    model = tmp_path / "model"
    hybrid.save(model)
    out = tmp_path / "export"
    assert armcal(["export", str(model), "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert line.startswith("wrote urdf")
    for name in FILE_NAMES.values():
        assert (out / name).is_file()
    cal = load(model)
    q = torch.as_tensor(sample_joints(cal.geometric_.robot, 8, np.random.default_rng(8)))
    with torch.no_grad():
        torch.testing.assert_close(torch.jit.load(str(out / "model.pt"))(q), cal.forward_base(q), atol=1e-9, rtol=0)
    urdf = yourdfpy.URDF.load(str(out / "robot.urdf"), build_scene_graph=True, load_meshes=False)
    assert urdf.num_actuated_joints == 6
    assert load_robot(out / "robot.toml").convention == cal.geometric_.robot.convention
    only = tmp_path / "only"
    assert armcal(["export", str(model), "--out", str(only), "--format", "urdf"]) == 0
    assert sorted(p.name for p in only.iterdir()) == ["robot.urdf"]
    assert armcal(["export", str(tmp_path / "missing"), "--out", str(only)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("armcal: error:") and len(err.splitlines()) == 1
    assert armcal(["export", str(model), "--out", str(tmp_path / "nope"), "--target", "nope"]) == 2  # a fresh --out: an existing one is refused first
    assert "target 'nope'" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Controller formats


def _rz(q: float) -> np.ndarray:
    c, s = math.cos(q), math.sin(q)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF rpy: R = Rz(yaw)·Ry(pitch)·Rx(roll), written out here, not taken from armcal."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    return T


@pytest.fixture(scope="module")
def ur_model(tmp_path_factory):
    robot = load_robot("ur10")
    meas, _ = simulate(robot, "realistic", 200, seed=9)
    cal = Calibrator(robot, method="lm", identification={"joint_errors": "none"}).fit(meas)
    path = tmp_path_factory.mktemp("ur") / "model"
    cal.save(path)
    return cal, path


def test_ur_kinematics_chain_is_the_identified_skeleton(tmp_path, ur_model):
    yaml = pytest.importorskip("yaml")
    cal, model = ur_model
    out = tmp_path / "ur"
    assert armcal(["export", str(model), "--out", str(out), "--format", "ur-kinematics"]) == 0
    doc = yaml.safe_load((out / "ur_kinematics.yaml").read_text())
    kin = doc["kinematics"]
    assert str(kin["hash"]).startswith("calib_")
    names = ["shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3"]
    robot = cal.geometric_.robot
    assert not np.allclose(robot.dh_table().numpy(), load_robot("ur10").dh_table().numpy())  # really the identified table
    for q in sample_joints(robot, 10, np.random.default_rng(10)):
        T = np.eye(4)
        for name, qi in zip(names, q):
            e = kin[name]
            O = _rpy(e["roll"], e["pitch"], e["yaw"])
            O[:3, 3] = [e["x"], e["y"], e["z"]]
            T = T @ O @ _rz(qi)
        ref = forward_kinematics_naive(q, robot.dh_table().numpy(), robot.convention)  # T_base_flange, mm
        assert np.abs(T[:3, 3] * 1000.0 - ref[:3, 3]).max() < 1e-6  # mm
        assert np.abs(T[:3, :3] - ref[:3, :3]).max() < 1e-9


# ur_description's ur5e/default_kinematics.yaml (Universal Robots' ROS description), as published
_UR5E_DEFAULT_KINEMATICS = {
    "shoulder": (0, 0, 0.1625, 0, 0, 0),
    "upper_arm": (0, 0, 0, 1.570796327, 0, 0),
    "forearm": (-0.425, 0, 0, 0, 0, 0),
    "wrist_1": (-0.3922, 0, 0.1333, 0, 0, 0),
    "wrist_2": (0, -0.0997, -2.044881182297852e-11, 1.570796327, 0, 0),
    "wrist_3": (0, 0.0996, -2.042830148012698e-11, 1.570796326589793, 3.141592653589793, 3.141592653589793),
}


def test_ur_kinematics_of_the_nominal_arm_is_ur_descriptions_default(tmp_path):
    """The nominal UR5e's file holds ur_description's own default kinematics, joint by joint (so
    every link frame, and its meshes, sits where the description puts it); a UR from a robot file
    without a configuration key is a UR by its name."""
    yaml = pytest.importorskip("yaml")
    from armcal.export import to_ur_kinematics

    robot = load_robot("ur5e")
    meas, _ = simulate(robot, "paper", 60, seed=1)
    cal = Calibrator(robot, method="nominal").fit(meas)
    kin = yaml.safe_load(to_ur_kinematics(cal))["kinematics"]
    for name, (x, y, z, roll, pitch, yaw) in _UR5E_DEFAULT_KINEMATICS.items():
        e = kin[name]
        assert [e["x"], e["y"], e["z"]] == pytest.approx([x, y, z], abs=1e-9), name
        np.testing.assert_allclose(_rpy(e["roll"], e["pitch"], e["yaw"])[:3, :3], _rpy(roll, pitch, yaw)[:3, :3], atol=1e-9, err_msg=name)
    text = robot_to_toml(robot).replace('configuration = "ur"\n', "").replace('name = "ur5e"', 'name = "ur5e_cell_3"')
    (tmp_path / "arm.toml").write_text(text)
    arm = load_robot(tmp_path / "arm.toml")
    assert arm.configuration is None
    cal2 = Calibrator(arm, method="nominal").fit(meas)
    assert yaml.safe_load(to_ur_kinematics(cal2))["kinematics"] == kin


def test_ur_kinematics_refuses_other_robots(tmp_path, hybrid, capsys):
    model = tmp_path / "model"
    hybrid.save(model)
    assert armcal(["export", str(model), "--out", str(tmp_path / "x"), "--format", "ur-kinematics"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Universal Robots" in err
    assert not (tmp_path / "x").exists()


def test_dh_table_export(tmp_path, ur_model, hybrid, capsys):
    import pandas as pd

    cal, model = ur_model
    out = tmp_path / "dh"
    assert armcal(["export", str(model), "--out", str(out), "--format", "dh-table"]) == 0
    printed = capsys.readouterr().out
    assert "geometry only" in printed and "mm RMS" in printed
    text = (out / "dh_table.csv").read_text()
    assert text.startswith("# armcal") and "mm RMS" in text
    df = pd.read_csv(out / "dh_table.csv", comment="#")
    assert list(df.columns) == ["joint", "parameter", "unit", "nominal", "identified", "delta", "std"]
    assert len(df) == 30
    ident = cal.geometric_.robot.dh_table().numpy()
    nom = load_robot("ur10").dh_table().numpy()
    a2 = df[(df.joint == 2) & (df.parameter == "a")].iloc[0]
    assert a2.unit == "mm" and a2.identified == pytest.approx(ident[1, 0]) and a2.nominal == pytest.approx(nom[1, 0])
    assert a2.delta == pytest.approx(ident[1, 0] - nom[1, 0])
    th3 = df[(df.joint == 3) & (df.parameter == "theta")].iloc[0]
    assert th3.unit == "deg" and th3.identified == pytest.approx(math.degrees(ident[2, 3]))
    stds = {p.name: p.std for p in cal.identification_.parameters if p.group == "kinematics" and p.status == "identified"}
    assert a2["std"] == pytest.approx(stds["a2"])
    assert df["std"].notna().sum() == len(stds)
    # a network model: skeleton alone beside the full model, from the validation split
    from armcal.export import accuracy_note

    note = accuracy_note(hybrid)
    assert "skeleton alone" in note and "full model" in note


def test_network_features_equal_the_naive_encoding():
    """The precomputed-index encoding of the fast path is the paper's encoding (naive twin)."""
    from armcal.learning.encoding import encode_joints_naive
    from armcal.learning.networks import ResidualNetworks

    q = np.random.default_rng(11).uniform(-3, 3, (7, 6))
    net = ResidualNetworks()
    np.testing.assert_allclose(net.standardise(torch.as_tensor(q)).numpy(), encode_joints_naive(q), atol=1e-15)
    assert set(net.state_dict()) == set(ResidualNetworks().to_arrays())
    assert "_pair_i" not in net.state_dict()  # model files keep their keys
