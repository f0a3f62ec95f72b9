"""Per-point measurement uncertainty: the columns, the weighted identification, the GPs' noise
shape, the simulated u95 and --ignore-uncertainty."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.stats import chi2

from armcal.calibrator import Calibrator
from armcal.cli import main
from armcal.data.measurements import Measurements
from armcal.data.uncertainty import U95_PER_SIGMA, point_sigma_mm, relative_weights, without_uncertainty
from armcal.errors import DataError
from armcal.simulate import play, sample_joints, simulate, true_pose


def test_columns_give_sigma_and_bad_cells_one_line():
    assert U95_PER_SIGMA == pytest.approx(np.sqrt(chi2.ppf(0.95, 3)))  # scipy's chi-square, not ours
    q, P = np.zeros((3, 6)), np.zeros((3, 3))
    m = Measurements(q, P, extra=pd.DataFrame({"u95_mm": [0.028, 0.056, 0.14]}), source="f.csv")
    assert point_sigma_mm(m) == pytest.approx(np.array([0.028, 0.056, 0.14]) / U95_PER_SIGMA)
    assert point_sigma_mm(Measurements(q, P, extra=pd.DataFrame({"sigma_mm": [1.0, 2.0, 3.0]}))) == pytest.approx([1.0, 2.0, 3.0])
    assert point_sigma_mm(Measurements(q, P)) is None and point_sigma_mm(without_uncertainty(m)) is None
    w = relative_weights(point_sigma_mm(m))
    assert np.mean(w**2) == pytest.approx(1.0) and w[0] / w[2] == pytest.approx(5.0)
    with pytest.raises(DataError, match=r"f.csv: row 2: u95_mm is '-1'; expected a positive number"):
        point_sigma_mm(Measurements(q, P, extra=pd.DataFrame({"u95_mm": ["0.1", "-1", "x"]}), source="f.csv"))
    with pytest.raises(DataError, match="both u95_mm and sigma_mm"):
        point_sigma_mm(Measurements(q, P, extra=pd.DataFrame({"u95_mm": [1.0] * 3, "sigma_mm": [1.0] * 3})))


@pytest.fixture(scope="module")
def spread():
    """Noise-free poses of a virtual arm, a third of them measured 20× worse, labelled by u95."""
    meas, truth = simulate("staubli_tx2_90l", "realistic", 90, seed=5)
    P, R = true_pose(truth, meas.q)
    rng = np.random.default_rng(1)
    sigma = np.where(np.arange(90) % 3 == 0, 0.2, 0.01)
    noisy = Measurements(meas.q, P + sigma[:, None] * rng.standard_normal((90, 3)), R, extra=pd.DataFrame({"u95_mm": U95_PER_SIGMA * sigma}))
    fresh = play(truth, sample_joints(truth.robot, 300, np.random.default_rng(2)), noise=False)
    return noisy, fresh


def _error(cal, fresh) -> float:
    return float(np.linalg.norm(cal.predict(fresh.q)[0] - fresh.position, axis=1).mean())


def test_weighted_identification_trusts_the_better_points(spread):
    noisy, fresh = spread
    kw = dict(method="lm", identification={"joint_errors": "all", "outliers": "keep"})
    weighted = Calibrator("staubli_tx2_90l", **kw).fit(noisy)
    ignored = Calibrator("staubli_tx2_90l", point_uncertainty=False, **kw).fit(noisy)
    assert _error(weighted, fresh) < 0.6 * _error(ignored, fresh)
    assert weighted.provenance_["point_uncertainty"]["used"] is True and ignored.provenance_["point_uncertainty"]["used"] is False
    # equal u95 on every row: the same model as without the column
    same = Measurements(noisy.q, noisy.position, noisy.rotation, extra=pd.DataFrame({"u95_mm": np.full(noisy.n, 0.05)}))
    a = Calibrator("staubli_tx2_90l", **kw).fit(same).geometric_.robot.dh_table()
    b = Calibrator("staubli_tx2_90l", **kw).fit(without_uncertainty(same)).geometric_.robot.dh_table()
    assert torch.allclose(a, b, atol=1e-8)


def test_gp_noise_shape_gradient_and_round_trip():
    from armcal.learning.gp import ResidualGP, shared_nll

    rng = np.random.default_rng(0)
    X = torch.as_tensor(rng.standard_normal((30, 4)))
    Y = torch.as_tensor(rng.standard_normal((30, 3)))
    rho = torch.as_tensor(rng.uniform(0.2, 3.0, 30))
    theta = np.r_[np.log([0.7, 1.2, 0.9, 2.0]), 0.1, np.log(0.2)]
    _, g = shared_nll(theta, X, Y, "matern52", rho)
    h = 1e-6
    fd = [(shared_nll(theta + h * e, X, Y, "matern52", rho)[0] - shared_nll(theta - h * e, X, Y, "matern52", rho)[0]) / (2 * h) for e in np.eye(6)]
    assert g == pytest.approx(np.array(fd), rel=1e-5, abs=1e-8)
    q = rng.uniform(-2, 2, (40, 6))
    dP = 0.05 * np.sin(q[:, :3]) + 0.01 * rng.standard_normal((40, 3))
    gp = ResidualGP(kernel="matern52", solver="analytic", cv_folds=3).fit(q, dP, point_sigma_mm=rng.uniform(0.005, 0.05, 40))
    back = ResidualGP.from_dict(json.loads(json.dumps(gp.to_dict())), gp.to_arrays())
    assert "gp_position_noise_scale" in gp.to_arrays()
    assert np.array_equal(back.predict(q[:5])[0], gp.predict(q[:5])[0])
    plain = ResidualGP(kernel="matern52", solver="analytic", cv_folds=3).fit(q, dP)
    assert not np.allclose(plain.predict(q[:5])[0], gp.predict(q[:5])[0])


def test_simulate_draws_the_noise_it_writes():
    meas, truth = simulate("ur10", "realistic", 400, seed=3, noise_spread=5.0, u95=True)
    sigma = meas.extra["u95_mm"].to_numpy() / U95_PER_SIGMA
    assert 4.0 < sigma.max() / sigma.min() < 8.0  # 5× the spread, times the distance law
    P, _ = true_pose(truth, meas.q)
    z = (meas.position - P) / sigma[:, None]
    assert 0.9 < z.std() < 1.1  # drawn with that σ: normalised errors are unit Gaussians
    plain, _ = simulate("ur10", "realistic", 400, seed=3)
    assert plain.extra is None and not np.array_equal(plain.position, meas.position)


def test_cli_writes_u95_and_records_its_use(tmp_path, capsys):
    data = tmp_path / "c.csv"
    assert main(["simulate", "--robot", "staubli_tx2_90l", "--n", "60", "--noise-spread", "5", "--u95", "--out", str(data)]) == 0
    assert "u95_mm" in pd.read_csv(data).columns
    for flag, used in (([], True), (["--ignore-uncertainty"], False)):
        out = tmp_path / f"m{used}"
        assert main(["calibrate", str(data), "--robot", "staubli_tx2_90l", "--method", "lm", "--no-uncertainty", "--out", str(out), *flag]) == 0
        assert ("ignored (--ignore-uncertainty)" in capsys.readouterr().out) is not used
        assert json.loads((out / "model.json").read_text())["provenance"]["point_uncertainty"]["used"] is used
