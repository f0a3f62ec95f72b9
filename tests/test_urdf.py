"""Robots read from a URDF: the chain, its FK against the DH table and yourdfpy, identification in
the URDF parameterisation, the calibrated URDF written back, and the one-line refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from armcal.errors import RobotFileError
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_naive, forward_kinematics_numpy
from armcal.geometry.rotations import pose_from_xyz_rpy
from armcal.model.robot import load_robot, parse_robot, robot_to_toml
from ur5e_urdf import JOINT_NAMES, LINK_NAMES, ur5e_urdf

yourdfpy = pytest.importorskip("yourdfpy")
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")

RZ_PI = np.diag([-1.0, -1.0, 1.0, 1.0])  # T_base_link_base: ur_description's base_link is the DH base turned by π about z


@pytest.fixture(scope="module")
def urdf_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("urdf") / "ur5e.urdf"
    p.write_text(ur5e_urdf())
    return p


@pytest.fixture(scope="module")
def ur5e(urdf_path):
    return load_robot(urdf_path)


def _yourdfpy_fk(text_or_path, q, tip="tool0", base="base_link"):
    u = yourdfpy.URDF.load(str(text_or_path), build_scene_graph=True, load_meshes=False)
    out = []
    for row in np.atleast_2d(q):
        u.update_cfg(row)
        T = np.array(u.get_transform(tip, base))
        T[:3, 3] *= 1000.0
        out.append(T)
    return np.stack(out)


def test_chain_read_with_fixed_joints_folded(ur5e):
    assert ur5e.convention == "urdf" and ur5e.n_joints == 6
    assert [j.name for j in ur5e.joints] == JOINT_NAMES
    assert (ur5e.urdf.base_link, ur5e.urdf.tip_link) == ("base_link", "tool0")
    first, last = ur5e.joints[0], ur5e.joints[-1]
    assert first.parent == "base_link" and first.child == "shoulder_link"  # base_link_inertia folded in
    assert first.xyz == pytest.approx((0.0, 0.0, 162.5)) and abs(first.rpy[2]) == pytest.approx(180.0)
    # wrist_3 (π/2, π, π) · flange (0, -π/2, -π/2) · tool0 (π/2, 0, π/2) = Rx(-π/2): tool0 is the DH flange
    assert last.rpy == pytest.approx((-90.0, 0.0, 0.0), abs=1e-12) and last.axis == (0.0, 0.0, 1.0) and last.point == (0.0, 0.0, 0.0)
    assert ur5e.joints[2].max == pytest.approx(180.0)  # the elbow's ±π of joint_limits.yaml


def test_fk_equals_the_dh_builtin_and_yourdfpy(ur5e, urdf_path):
    q = np.random.default_rng(0).uniform(-math.pi, math.pi, (50, 6))
    T = ur5e.fk(q).numpy()
    dh = load_robot("ur5e").fk(q).numpy()
    assert np.abs(T - RZ_PI @ dh).max() < 1e-9  # mm: the same arm, base frames Rz(π) apart, tool0 = DH frame 6
    assert np.abs(T[:5] - _yourdfpy_fk(urdf_path, q[:5])).max() < 1e-9
    table = ur5e.dh_table()
    assert np.abs(forward_kinematics_numpy(q, table, "urdf") - T).max() < 1e-9
    assert np.abs(forward_kinematics_naive(q, table.numpy(), "urdf") - T).max() < 1e-9


def test_general_axes_points_and_prismatic_agree_with_the_naive_twin():
    rng = np.random.default_rng(3)
    t = np.zeros((5, 13))
    t[:, :3], t[:, 3:7] = rng.normal(0, 200, (5, 3)), rng.normal(0, 1, (5, 4))
    a = rng.normal(size=(5, 3))
    t[:, 7:10], t[:, 10:13] = a / np.linalg.norm(a, axis=1, keepdims=True), rng.normal(0, 50, (5, 3))
    q = rng.normal(size=(2, 3, 5))  # any leading batch shape
    for prismatic in (None, [False, True, False, False, True]):
        ref = forward_kinematics_naive(q.reshape(-1, 5), t, "urdf", prismatic=prismatic).reshape(2, 3, 4, 4)
        fast = forward_kinematics(torch.as_tensor(q), torch.as_tensor(t), "urdf", prismatic=prismatic).numpy()
        assert np.abs(fast - ref).max() < 1e-9
        assert np.abs(forward_kinematics_numpy(q, t, "urdf", prismatic=prismatic) - ref).max() < 1e-9


def _campaign(robot, truth, n, seed):
    from armcal.data.measurements import Measurements

    rng = np.random.default_rng(seed)
    q = rng.uniform(-math.pi, math.pi, (n, robot.n_joints))
    B = pose_from_xyz_rpy([2000.0, 300.0, -100.0], [0.1, 0.2, 1.0]).numpy()
    tool = pose_from_xyz_rpy([3.0, -4.0, 120.0], [0.3, -0.2, 1.0]).numpy()
    T = B @ truth.fk(q, base=False, tool=False).numpy() @ tool
    return Measurements(q=q, position=T[:, :3, 3], rotation=T[:, :3, :3]), B, tool


@pytest.fixture(scope="module")
def perturbed(ur5e):
    rng = np.random.default_rng(1)
    t = ur5e.dh_table().numpy().copy()
    t[:, :3] += rng.normal(0.0, 0.3, (6, 3))  # mm
    t[:, 3:7] += rng.normal(0.0, 0.003, (6, 4))  # rad
    return ur5e.with_dh_table(t)


def test_analytic_jacobian_matches_autograd_and_finite_differences(ur5e, perturbed):
    from armcal.identification.problem import Problem, layout
    from armcal.model.geometric import GeometricModel

    meas, B, tool = _campaign(ur5e, perturbed, 12, 2)
    model = GeometricModel.nominal(ur5e, meas.sessions, meas.targets)
    model.bases = {s: B for s in model.bases}
    model.tools = {t: tool for t in model.tools}
    params = layout(ur5e, list(model.bases), list(model.tools), set())
    assert sum(p.group == "kinematics" for p in params) == 6 * 7
    prob = Problem(meas, model, params, 1e4)
    r, J = prob.jacobian()
    _, Ja = prob.jacobian_autograd()
    assert torch.abs(J - Ja).max() < 1e-9 * torch.abs(Ja).max()
    h = 1e-6
    fd = torch.stack([(prob.residual(h * e) - prob.residual(-h * e)) / (2 * h) for e in torch.eye(len(params), dtype=torch.float64)], dim=1)
    assert torch.abs(J - fd).max() < 1e-5 * torch.abs(fd).max()


def test_identification_recovers_a_perturbed_urdf_arm(ur5e, perturbed):
    from armcal.identification.identify import identify

    meas, B, tool = _campaign(ur5e, perturbed, 40, 4)
    res = identify(meas, ur5e, "lm")
    assert res.rms_position_mm < 1e-6 and 24 <= res.n_identified < res.n_candidates
    check, _, _ = _campaign(ur5e, perturbed, 30, 5)
    m = res.model
    P = (m.bases["default"] @ m.robot.fk(check.q, base=False, tool=False).numpy() @ m.tools["default"])[:, :3, 3]
    assert np.abs(P - check.position).max() < 1e-6  # mm, poses it was not fitted on
    assert {p.name for p in res.parameters if p.group == "kinematics" and p.status == "identified"} >= {"offset2", "x3", "x4"}


def test_calibrated_urdf_keeps_names_and_origins(ur5e, perturbed, tmp_path):
    from armcal.calibrator import Calibrator, load
    from armcal.export import export_model

    meas, _, _ = _campaign(ur5e, perturbed, 60, 6)
    cal = Calibrator(ur5e, method="lm").fit(meas)
    cal.save(tmp_path / "model")
    back = load(tmp_path / "model")
    saved, fitted = back.geometric_.robot, cal.geometric_.robot
    assert (saved.joints, saved.urdf) == (fitted.joints, fitted.urdf)  # robot.toml round-trips, the URDF text with it
    assert parse_robot(robot_to_toml(ur5e)) == ur5e
    files = export_model(back, tmp_path / "out", ("urdf", "toml", "torchscript"))
    q = np.random.default_rng(9).uniform(-math.pi, math.pi, (4, 6))
    T = torch.jit.load(str(files["torchscript"]))(torch.as_tensor(q)).numpy()
    assert np.abs(T[:, :3, 3] - back.predict_base(q)[0]).max() < 1e-9  # the scripted URDF chain is the model's
    u = yourdfpy.URDF.load(str(files["urdf"]), build_scene_graph=True, load_meshes=False)
    assert sorted(u.link_map) == sorted(LINK_NAMES)
    assert sorted(u.joint_map) == sorted(JOINT_NAMES + ["base_link-base_link_inertia", "base_link-base_fixed_joint", "wrist_3-flange", "flange-tool0"])
    q = np.random.default_rng(7).uniform(-math.pi, math.pi, (5, 6))
    identified = cal.geometric_.robot.fk(q, base=False, tool=False).numpy()
    assert np.abs(_yourdfpy_fk(files["urdf"], q) - identified).max() < 1e-6  # mm: the offsets folded into the origins
    assert np.abs(_yourdfpy_fk(files["urdf"], q, tip="base") - RZ_PI).max() < 1e-12  # fixed joints as they were
    assert load_robot(files["toml"]).joints == cal.geometric_.robot.joints


def _edit(text: str, before: str, insert: str) -> str:
    i = text.index(before)
    return text[:i] + insert + text[i:]


def test_bad_input_gets_one_line(tmp_path, urdf_path):
    with pytest.raises(RobotFileError, match="no such URDF file"):
        load_robot(tmp_path / "missing.urdf")
    with pytest.raises(RobotFileError, match="'nope' is not a link of this URDF; its links: base_link"):
        load_robot(urdf_path, tip_link="nope")
    tree = tmp_path / "tree.urdf"
    tree.write_text(_edit(ur5e_urdf(), "</robot>", '<link name="camera"/><joint name="pan" type="revolute"><parent link="wrist_1_link"/>'
                          '<child link="camera"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>\n'))
    with pytest.raises(RobotFileError, match=r"a tree with 2 tips below 'base_link' \(camera, tool0\); name the chain's end with --tip-link"):
        load_robot(tree)
    assert load_robot(tree, tip_link="tool0").n_joints == 6
    assert [j.name for j in load_robot(tree, tip_link="camera").joints][-1] == "pan"
    floating = tmp_path / "floating.urdf"
    floating.write_text(ur5e_urdf().replace('name="elbow_joint" type="revolute"', 'name="elbow_joint" type="floating"'))
    with pytest.raises(RobotFileError, match="joint 'elbow_joint' is floating: armcal calibrates chains of revolute, continuous and prismatic joints"):
        load_robot(floating)
    with pytest.raises(RobotFileError, match="pick the chain of a URDF"):
        load_robot("ur5e", tip_link="tool0")
    with pytest.raises(Exception, match="takes a DH robot"):
        load_robot(urdf_path).require_dh("the virtual robot (armcal simulate)")


def test_continuous_and_prismatic_joints(tmp_path):
    text = ur5e_urdf().replace('name="wrist_3_joint" type="revolute"', 'name="wrist_3_joint" type="continuous"')
    text = text.replace('name="shoulder_pan_joint" type="revolute"', 'name="shoulder_pan_joint" type="prismatic"')
    text = text.replace('<limit lower="-6.283185307179586" upper="6.283185307179586" effort="150.0" velocity="3.14"/>\n  </joint>\n  <joint name="shoulder_lift_joint"',
                        '<limit lower="-0.5" upper="0.5" effort="150.0" velocity="3.14"/>\n  </joint>\n  <joint name="shoulder_lift_joint"', 1)
    p = tmp_path / "track.urdf"
    p.write_text(text)
    r = load_robot(p)
    assert r.prismatic == (True, False, False, False, False, False)
    assert (r.joints[0].min, r.joints[0].max) == (-500.0, 500.0) and (r.joints[-1].min, r.joints[-1].max) == (-360.0, 360.0)
    q = np.random.default_rng(8).uniform(-0.4, 0.4, (4, 6))
    qm = q.copy()
    qm[:, 0] *= 1000.0  # armcal: mm; the URDF: m
    assert np.abs(r.fk(qm).numpy() - _yourdfpy_fk(p, q)).max() < 1e-9
