"""The check before any fit (data consistent with the robot, base and tool left free) and the
refusal of a poor fit: each unit or convention mix-up refused with its fix named, clean data pass."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from armcal.cli import main
from armcal.data.tables import read_measurements, write_measurements
from armcal.errors import ArmcalError, DataError, PoorFitError
from armcal.identification.consistency import check_consistency, consistency
from armcal.identification.identify import IdentificationOptions, Status, identify
from armcal.model.robot import load_robot
from armcal.simulate import simulate

from helpers import find_series_c, tracker_campaign

SERIES_C = find_series_c()
needs_series_c = pytest.mark.skipif(SERIES_C is None, reason="shared/data/ipa-robot-accuracy/Series_C not found beside the repository")
UR10 = load_robot("ur10")


def _source(kind: str):
    """300 poses of real UR10 data (Series C) or of the realistic virtual UR10."""
    if kind == "series_c":
        if SERIES_C is None:
            pytest.skip("Series C not found beside the repository")
        return read_measurements(SERIES_C, layout="ipa-series-c").subset(np.arange(0, 2700, 9))
    return simulate(UR10, "realistic", 300, seed=0)[0]


# corruption -> (what the file holds, how the layout reads it, the fix the refusal must name)
CORRUPTIONS = {
    "quaternion xyzw read as wxyz": "order = 'xyzw'",
    "positions in m read as mm": "positions look like metres",
    "joints in rad read as deg": "--joint-units rad",
    "joints in deg read as rad": "--joint-units deg",
    "euler XYZ read as xyz": "sequence = 'XYZ'",
    "position-only in m": "positions look like metres",
}


def _write(tmp_path, meas, corruption: str | None):
    """The campaign as a foreign CSV and a layout TOML that reads it with ``corruption``."""
    q, P, R = meas.q, meas.position, meas.rotation
    joint_units = "rad"
    if corruption == "joints in rad read as deg":
        joint_units = "deg"
    if corruption == "joints in deg read as rad":
        q = np.degrees(q)
    if corruption in ("positions in m read as mm", "position-only in m"):
        P = P / 1000.0
    df = pd.DataFrame({**{f"J{k + 1}": q[:, k] for k in range(6)}, "X": P[:, 0], "Y": P[:, 1], "Z": P[:, 2]})
    quat = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    orientation = '[orientation]\nform = "quaternion"\ncolumns = ["QX", "QY", "QZ", "QW"]\norder = "xyzw"\n'
    if corruption == "quaternion xyzw read as wxyz":
        orientation = orientation.replace('order = "xyzw"\n', "")
    if corruption == "euler XYZ read as xyz":
        eul = Rotation.from_matrix(R).as_euler("XYZ", degrees=True)
        df[["RX", "RY", "RZ"]] = eul
        orientation = '[orientation]\nform = "euler"\ncolumns = ["RX", "RY", "RZ"]\nsequence = "xyz"\nunits = "deg"\n'
    else:
        df[["QX", "QY", "QZ", "QW"]] = quat
    if corruption == "position-only in m":
        orientation = ""
    df.to_csv(tmp_path / "m.csv", index=False)
    layout = tmp_path / "cell.toml"
    layout.write_text(
        'name = "cell"\n[joints]\ncolumns = ["J1", "J2", "J3", "J4", "J5", "J6"]\n'
        f'units = "{joint_units}"\n[position]\ncolumns = ["X", "Y", "Z"]\nunits = "mm"\n{orientation}',
        encoding="utf-8",
    )
    return tmp_path / "m.csv", layout


def _read(path, layout):
    with warnings.catch_warnings():  # the readers warn about units that look wrong; these tests are about the refusal
        warnings.simplefilter("ignore")
        return read_measurements(path, layout=layout)


@needs_series_c
def test_series_c_is_consistent():
    c = check_consistency(read_measurements(SERIES_C, layout="ipa-series-c"), UR10)
    assert c.ok and c.pairs > 2000
    assert c.position_mm < 2.0 and c.orientation_deg < 0.3  # a real arm: ≈ 0.7 mm, 0.1°


@pytest.mark.parametrize("protocol", ["realistic", "paper"])
def test_simulated_campaigns_are_consistent(protocol):
    # realistic: a real arm and tracker; paper: every DH angle 1° off, lengths +0.5 % (a gross arm, still consistent)
    meas, _ = simulate(load_robot("staubli_tx2_90l"), protocol, 300, seed=0)
    c = check_consistency(meas, load_robot("staubli_tx2_90l"))
    assert c.ok
    assert (c.position_mm, c.orientation_deg) < ((1.0, 0.3) if protocol == "realistic" else (30.0, 8.0))


@pytest.mark.parametrize("source", ["series_c", "simulated"])
def test_clean_file_through_a_layout_passes(tmp_path, source):
    path, layout = _write(tmp_path, _source(source), None)
    assert check_consistency(_read(path, layout), UR10).ok


@pytest.mark.parametrize("source", ["series_c", "simulated"])
@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_corruption_is_refused_with_its_fix(tmp_path, source, corruption):
    path, layout = _write(tmp_path, _source(source), corruption)
    meas = _read(path, layout)
    with pytest.raises(DataError) as err:
        check_consistency(meas, UR10)
    msg = str(err.value)
    assert CORRUPTIONS[corruption] in msg and "\n" not in msg
    assert "then positions agree to" in msg  # the fix named makes the data consistent
    assert "_" not in msg.replace(str(path), "")  # no Python identifiers


def test_both_units_forgotten_on_positions_only_is_refused_with_both_fixes(tmp_path):
    meas = _source("simulated").position_only()
    bad = replace(meas, q=np.radians(meas.q), position=meas.position / 1000.0)  # rad read as deg, m read as mm
    with pytest.raises(DataError, match=r"joint angles look like radians.*positions look like metres"):
        check_consistency(bad, UR10)


def test_data_of_another_arm_say_that_no_fix_helps():
    meas = _source("simulated")
    shuffled = replace(meas, q=meas.q[np.random.default_rng(0).permutation(meas.n)])  # joints of other poses
    with pytest.raises(DataError, match="no change of joint units .* makes them fit"):
        check_consistency(shuffled, UR10)


def test_too_few_poses_are_not_judged():
    meas = _source("simulated").subset(np.arange(8))
    assert check_consistency(meas, UR10).pairs == 0


def test_consistency_figures_are_seeded():
    meas = _source("simulated")
    assert consistency(meas, UR10, seed=3) == consistency(meas, UR10, seed=3)


# ----------------------------------------------------------------------------------------------
# identify: the check before the fit, the refusal of a poor fit


def _inverted(meas):
    return replace(meas, rotation=np.swapaxes(meas.rotation, 1, 2))


def test_identify_checks_consistency_before_the_fit_unless_told_not_to():
    robot, _, meas, _ = tracker_campaign(n=150, seed=4)
    with pytest.raises(DataError, match="quaternions look like|orientations look inverted"):
        identify(_inverted(meas), robot, "frames")
    # without the check, LM converges on the inverted rotations and leaves tens of degrees: refused as a poor fit
    with pytest.raises(PoorFitError, match="orientation RMS .* likely causes: an orientation convention mix-up"):
        identify(_inverted(meas), robot, "lm", {"check_consistency": False})
    res = identify(_inverted(meas), robot, "lm", {"check_consistency": False, "accept_poor_fit": True})
    assert res.rms_orientation_deg > 10.0


def test_fit_stopped_at_the_iteration_limit_is_refused():
    robot, _, meas, _ = tracker_campaign(n=150, seed=5)
    with pytest.raises(PoorFitError, match=r"stopped after \d+ iterations without converging"):
        identify(meas, robot, "lm", {"max_iterations": 2})
    res = identify(meas, robot, "lm", {"max_iterations": 2, "accept_poor_fit": True})
    assert res.status is Status.MAX_ITERATIONS


def test_a_stall_is_not_a_failure():
    # STALLED: no step lowers the cost, a minimum reached to rounding; SETTLED: the iteration limit
    # with the cost settled, a minimum to measurement precision; only MAX_ITERATIONS means failure
    from armcal.identification.identify import _refuse_poor_fit

    robot, _, meas, _ = tracker_campaign(n=150, seed=6, noise_mm=0.02, noise_deg=0.005)
    res = identify(meas, robot, "lm")
    assert set(Status) == {Status.CONVERGED, Status.STALLED, Status.SETTLED, Status.MAX_ITERATIONS}
    assert _refuse_poor_fit(replace(res, status=Status.STALLED), "x") is None
    assert _refuse_poor_fit(replace(res, status=Status.SETTLED), "x") is None
    with pytest.raises(PoorFitError, match="without converging"):
        _refuse_poor_fit(replace(res, status=Status.MAX_ITERATIONS), "x")


def test_options_validate_the_new_switches():
    assert IdentificationOptions().check_consistency is True and IdentificationOptions().accept_poor_fit is False
    o = IdentificationOptions(check_consistency=False, accept_poor_fit=True)
    assert IdentificationOptions.from_dict(o.to_dict()) == o
    with pytest.raises(ArmcalError, match="accept_poor_fit must be true or false"):
        IdentificationOptions(accept_poor_fit="yes")
    with pytest.raises(ArmcalError, match="unknown identification option"):
        IdentificationOptions.from_dict({"check_consistancy": False})


# ----------------------------------------------------------------------------------------------
# the CLI: one line, exit 2, no model directory


@pytest.mark.parametrize("corruption", ["quaternion xyzw read as wxyz", "positions in m read as mm", "joints in rad read as deg"])
def test_cli_refuses_a_corrupted_file_and_writes_nothing(tmp_path, capsys, corruption):
    path, layout = _write(tmp_path, _source("simulated"), corruption)
    out = tmp_path / "model"
    rc = main(["calibrate", str(path), "--robot", "ur10", "--layout", str(layout), "--method", "lm", "--out", str(out)])
    errors = [line for line in capsys.readouterr().err.splitlines() if "warning:" not in line]
    assert rc == 2 and not out.exists()
    assert len(errors) == 1 and CORRUPTIONS[corruption] in errors[0]


@needs_series_c
def test_cli_refuses_series_c_read_with_another_euler_sequence(tmp_path, capsys):
    from importlib import resources

    text = resources.files("armcal.data").joinpath("layouts", "ipa_series_c.toml").read_text(encoding="utf-8")
    (tmp_path / "wrong.toml").write_text(text.replace('sequence = "XYZ"', 'sequence = "ZYX"'), encoding="utf-8")
    out = tmp_path / "model"
    rc = main(["calibrate", str(SERIES_C), "--robot", "ur10", "--layout", str(tmp_path / "wrong.toml"), "--method", "lm", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "sequence = 'XYZ'" in err


def test_cli_poor_fit_is_refused_unless_accepted(tmp_path, capsys):
    meas, _ = simulate(UR10, "realistic", 200, seed=1)
    bad = np.random.default_rng(1).choice(meas.n, 30, replace=False)
    meas.position[bad] += np.random.default_rng(2).normal(0.0, 80.0, size=(30, 3))  # 15 % wild readings, kept
    write_measurements(meas, tmp_path / "m.csv")
    args = ["calibrate", str(tmp_path / "m.csv"), "--robot", "ur10", "--method", "lm", "--outliers", "keep"]
    rc = main([*args, "--out", str(tmp_path / "refused")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "refused").exists()
    assert "position RMS" in err and "--accept-poor-fit" in err
    assert main([*args, "--accept-poor-fit", "--out", str(tmp_path / "kept")]) == 0
    assert (tmp_path / "kept").is_dir()
