import math

import numpy as np
import pytest
import torch

from armcal.errors import ArmcalError, DataError
from armcal.model.geometric import GeometricModel
from armcal.identification.identify import IdentificationOptions, identify, initial_frames
from armcal.identification.problem import Problem, layout
from armcal.geometry.metrics import error_report
from armcal.model.robot import load_robot

from helpers import tracker_campaign


@pytest.mark.parametrize("convention", ["standard", "modified"])
@pytest.mark.parametrize("orientation", [True, False])
@pytest.mark.parametrize("sessions", [1, 2])
def test_analytic_jacobian_matches_autograd_and_finite_differences(convention, orientation, sessions):
    from dataclasses import replace

    robot, _, meas, _ = tracker_campaign(n=25, seed=3, orientation=orientation, sessions=sessions)
    meas.target[::3] = "probe2"  # a second tool frame on every third row
    robot = replace(robot, convention=convention)
    model = initial_frames(GeometricModel.nominal(robot, meas.sessions, meas.targets), meas)
    params = layout(robot, list(model.bases), list(model.tools), set(robot.parallel_links()))
    prob = Problem(meas, model, params, 500.0 if orientation else None)
    r1, J1 = prob.jacobian()
    r2, J2 = prob.jacobian_autograd()
    assert torch.allclose(r1, r2, atol=1e-9)
    assert torch.allclose(J1, J2, atol=1e-8 * float(J2.abs().max()))
    # central finite differences on a few columns
    h = 1e-6
    for j in [0, 4, 9, len(params) - 1, len(params) // 2]:
        e = torch.zeros(len(params), dtype=torch.float64)
        e[j] = h
        fd = (prob.residual(e) - prob.residual(-e)) / (2 * h)
        assert torch.allclose(fd, J1[:, j], atol=1e-5 * max(1.0, float(J1[:, j].abs().max())))


def test_lm_recovers_paper_perturbation_to_micrometres():
    robot, true, meas, frames = tracker_campaign(n=400, seed=1)
    res = identify(meas, robot, "lm")
    assert res.status.value == "converged"
    P, R = res.model.pose(meas.q)
    rep = error_report(meas.position, meas.rotation, P, R)
    assert rep["position_mm"]["max"] < 1e-3  # micrometres
    assert rep["orientation_deg"]["max"] < 1e-6
    # the base frame found by itself (tracker 2.6 m away, yaw 130 deg); the predicted poses are exact,
    # and the frames agree with the truth up to the parameters merged with them (d1, theta1)
    B = res.model.bases["default"]
    assert np.allclose(B[:3, :3] @ np.array([0, 0, 1.0]), frames["bases"][0][:3, :3] @ np.array([0, 0, 1.0]), atol=1e-9)
    fixed = {p.name for p in res.parameters if p.status == "fixed"}
    assert {"d1", "theta1", "a6", "alpha6", "d6", "theta6"} <= fixed


def test_lm_on_noisy_data_reports_std_and_stays_physical():
    robot, true, meas, _ = tracker_campaign(n=500, seed=2, noise_mm=0.02, noise_deg=0.005)
    res = identify(meas, robot, "lm")
    P, R = res.model.pose(meas.q)
    rep = error_report(meas.position, meas.rotation, P, R)
    assert rep["position_mm"]["rmse"] < 0.05  # noise RMS 0.035 mm
    by = {p.name: p for p in res.parameters}
    assert by["a2"].std is not None and 0 < by["a2"].std < 0.05
    assert abs(by["a2"].value - true.joints[1].a) < 5 * by["a2"].std + 1e-3
    # parallel joints 2-3: offsets stay physical (Table 2 of the paper had d2 = -20,141 mm)
    assert abs(by["d2"].value) < 5 and abs(by["d3"].value - 50) < 5
    assert "beta2" in by and by["beta2"].status == "identified"
    assert res.condition_number < 1e4


def test_position_only_campaign_fixes_tool_orientation():
    robot, true, meas, _ = tracker_campaign(n=300, seed=4, orientation=False)
    res = identify(meas, robot, "lm")
    by = {p.name: p for p in res.parameters}
    for k in ("rx", "ry", "rz"):
        assert by[f"tool[default].{k}"].status == "fixed"
    P, _ = res.model.pose(meas.q)
    assert np.abs(P - meas.position).max() < 1e-3


def test_frames_method_equals_truth_when_kinematics_are_nominal():
    robot = load_robot("ur10")
    _, _, meas, frames = tracker_campaign("ur10", n=200, seed=5, dh=robot.dh_table().numpy())
    res = identify(meas, robot, "frames")
    assert np.allclose(res.model.bases["default"], frames["bases"][0], atol=1e-6)
    assert np.allclose(res.model.tools["default"], frames["tool"], atol=1e-6)
    assert all(p.status == "fixed" for p in res.parameters if p.group == "kinematics")


def test_two_sessions_get_their_own_base():
    robot, true, meas, frames = tracker_campaign(n=300, seed=6, sessions=2)
    res = identify(meas, robot, "lm")
    assert set(res.model.bases) == {"s1", "s2"}
    P, _ = res.model.pose(meas.q, meas.session)
    assert np.abs(P - meas.position).max() < 1e-3


def test_outliers_are_rejected_and_reported():
    robot, true, meas, _ = tracker_campaign(n=300, seed=7, noise_mm=0.02, noise_deg=0.005)
    meas.position[[10, 200]] += np.array([3.0, -2.0, 4.0])  # two bad tracker readings
    res = identify(meas, robot, "lm")
    assert res.outliers == [10, 200]
    res_keep = identify(meas, robot, "lm", {"outliers": "keep"})
    assert res_keep.outliers == []
    assert res.rms_position_mm < res_keep.rms_position_mm


def test_too_few_poses_is_a_clear_error():
    robot, _, meas, _ = tracker_campaign(n=8, seed=8)
    with pytest.raises(DataError, match="poses"):
        identify(meas, robot, "lm")


def test_options_reject_unknown_keys():
    with pytest.raises(ArmcalError, match="unknown identification option"):
        IdentificationOptions.from_dict({"damping": 3})
    with pytest.raises(ArmcalError, match="orientation_weight"):
        IdentificationOptions.from_dict({"orientation_weight": -1})
    with pytest.raises(ArmcalError, match="valid: .*joint_errors.*outliers"):
        IdentificationOptions.from_dict({"damping": 3})


@pytest.mark.parametrize(
    "bad",
    [
        {"outliers": "bogus"},
        {"orientation_weight": 0.0},
        {"orientation_weight": True},
        {"orientation_weight": "big"},
        {"joint_errors": "auto"},
        {"max_iterations": 0},
        {"max_iterations": 2.5},
        {"identifiability_tol": 0.0},
        {"identifiability_tol": 1.0},
        {"ftol": -1.0},
        {"xtol": float("nan")},
        {"outlier_sigma": 0},
        {"parallel_tol_deg": -1.0},
    ],
)
def test_options_validate_on_construction(bad):
    name = next(iter(bad))
    with pytest.raises(ArmcalError, match=name):
        IdentificationOptions(**bad)
    with pytest.raises(ArmcalError, match=name):
        IdentificationOptions.from_dict(bad)


def test_options_round_trip_and_are_frozen():
    from dataclasses import FrozenInstanceError

    opts = IdentificationOptions(orientation_weight=800.0, outliers="keep", joint_errors="harmonics")
    assert IdentificationOptions.from_dict(opts.to_dict()) == opts
    assert IdentificationOptions.from_dict(None) == IdentificationOptions()
    with pytest.raises(FrozenInstanceError):
        opts.outliers = "bogus"


def test_package_exports_the_function_and_the_module_stays_importable():
    import importlib
    import sys

    import armcal
    import armcal.identification as pkg
    from armcal.identification.identify import identify as from_module

    assert pkg.identify is from_module is identify is armcal.identify
    assert callable(pkg.identify)
    module = importlib.import_module("armcal.identification.identify")
    assert module is sys.modules["armcal.identification.identify"] and module.identify is identify
    for name in ("IdentificationOptions", "IdentificationResult", "ParameterInfo", "Status", "initial_frames"):
        assert getattr(pkg, name) is getattr(module, name)


def test_base_refit_only_moves_the_base():
    robot, true, meas, frames = tracker_campaign(n=200, seed=9)
    res = identify(meas, robot, "lm")
    _, _, meas2, frames2 = tracker_campaign(n=200, seed=10, sessions=2)
    second = meas2.subset(meas2.session == "s2")
    new = identify(second, res.model, "base")
    P, _ = new.model.pose(second.q)
    assert np.abs(P - second.position).max() < 1e-3
    assert np.allclose(new.model.robot.dh_table(), res.model.robot.dh_table())


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_joint_error_jacobian_matches_autograd(convention):
    from dataclasses import replace

    from armcal.model.joint_errors import JointErrorModel

    robot, _, meas, _ = tracker_campaign(n=30, seed=11)
    robot = replace(robot, convention=convention)
    model = initial_frames(GeometricModel.nominal(robot), meas)
    model.joints = JointErrorModel.for_kind("all", robot)
    model.joints.coefficients = np.random.default_rng(0).normal(0, 1e-4, len(model.joints.coefficients))
    params = layout(robot, list(model.bases), list(model.tools), set(robot.parallel_links()), model.joints)
    prob = Problem(meas, model, params, 800.0)
    r1, J1 = prob.jacobian()
    r2, J2 = prob.jacobian_autograd()
    assert torch.allclose(r1, r2, atol=1e-9)
    assert torch.allclose(J1, J2, atol=1e-9 * float(J2.abs().max()))


def test_lm_identifies_gear_harmonics_and_gravity_compliance():
    """A noise-free arm with gear errors and gravity sag: geometric LM leaves tenths of a mm,
    the joint-error model removes them down to micrometres."""
    from armcal.model.joint_errors import JointErrorModel

    robot = load_robot("staubli_tx2_90l")
    truth = JointErrorModel.for_kind("all", robot)
    rng = np.random.default_rng(12)
    w = np.zeros(len(truth.coefficients))
    names = truth.feature_names()
    for k, name in enumerate(names):
        if ".sin" in name or ".cos" in name:
            w[k] = math.radians(rng.uniform(0.003, 0.01))
    w[names.index("q2.gravity@frame3")] = 2e-5  # rad per metre of lever arm
    w[names.index("q3.gravity@frame4")] = 3e-5
    truth.coefficients = w
    _, true, meas_real, _ = tracker_campaign(n=600, seed=12)
    q_real = meas_real.q + truth.delta_q(torch.as_tensor(meas_real.q)).numpy()
    T = true.fk(q_real, base=False, tool=False).numpy()  # base and tool identity here
    meas_real.position = T[:, :3, 3]
    meas_real.rotation = T[:, :3, :3]
    plain = identify(meas_real, robot, "lm")
    full = identify(meas_real, robot, "lm", {"joint_errors": "all"})
    assert plain.rms_position_mm > 0.05
    assert full.rms_position_mm < 2e-3
    assert full.rms_orientation_deg < 1e-5
    # features that are zero up to rounding (points on the joint's own axis) stay unfitted
    by = {p.name: p for p in full.parameters}
    assert by["δq3.gravity@frame3"].status == "fixed" and by["δq6.gravity@frame6"].status == "fixed"
    assert np.abs(full.model.joints.coefficients).max() < 1.0


class _Crawl:
    """A one-parameter problem whose steps move 1 % of the way: r = [x − 1, c]; the cost's
    relative fall per step is ~0.02·(x − 1)²/c², tiny when c is large (a crawl that has settled)."""

    def __init__(self, c: float):
        self.params, self.x, self.c = [object()], 0.0, c

    def jacobian(self):
        return torch.tensor([self.x - 1.0, self.c], dtype=torch.float64), torch.tensor([[1.0], [0.0]], dtype=torch.float64)

    def apply(self, delta):
        return self.x + 0.01 * float(delta[0])

    def cost(self, model=None):
        x = self.x if model is None else model
        return 0.5 * ((x - 1.0) ** 2 + self.c**2)

    def set_state(self, model):
        self.x = model


def test_a_run_that_reaches_the_iteration_limit_with_its_cost_settled_says_so():
    """The iteration limit with the cost settled (its last 10 steps lower it by < 1e-6 of it) is
    ``settled``, not a failure; with the cost still falling it stays ``max_iterations``."""
    from armcal.identification.lm import Status, levenberg_marquardt

    settled = levenberg_marquardt(_Crawl(1000.0), [0], max_iterations=100, ftol=1e-12, xtol=1e-12)
    assert settled.status is Status.SETTLED and settled.iterations == 100
    assert 0 < settled.costs[-11] - settled.costs[-1] <= 1e-6 * settled.costs[-1]
    moving = levenberg_marquardt(_Crawl(0.01), [0], max_iterations=100, ftol=1e-12, xtol=1e-12)
    assert moving.status is Status.MAX_ITERATIONS
