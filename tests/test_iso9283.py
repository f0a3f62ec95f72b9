"""ISO 9283 pose accuracy / repeatability against values worked out by hand, input checks, the
CLI, and the cube test on a virtual arm."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from armcal.cli import main
from armcal.errors import DataError
from armcal.iso9283 import check_cycles, cube_poses, cube_test, iso9283_report, report_to_dict, truth_frames
from armcal.model.geometric import GeometricModel
from armcal.model.robot import load_robot
from armcal.simulate import save_truth, simulate


def _quat_wxyz(rpy_deg):
    """scipy's extrinsic "xyz" is R = Rz(c)·Ry(b)·Rx(a); scipy writes x, y, z, w."""
    x, y, z, w = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_quat()
    return [w, x, y, z]


# Two poses × three cycles with simple numbers.
# P1: commanded (−1, 4, 0), (a, b, c) = (180, 0, 0) deg; attained (1, 1, 0), (1, −1, 0), (4, 0, 0)
#     with (179, 1, 0), (−179, 2, 0), (180, 3, 3) deg (roll crosses ±180°).
# P2: commanded (10, 10, 10), (0, 0, 90) deg; attained z = 11, 13, 12 with c = 89, 90, 94 deg.
HAND = [
    ("P1", 1, (-1, 4, 0), (180, 0, 0), (1, 1, 0), (179, 1, 0)),
    ("P1", 2, (-1, 4, 0), (180, 0, 0), (1, -1, 0), (-179, 2, 0)),
    ("P1", 3, (-1, 4, 0), (180, 0, 0), (4, 0, 0), (180, 3, 3)),
    ("P2", 1, (10, 10, 10), (0, 0, 90), (10, 10, 11), (0, 0, 89)),
    ("P2", 2, (10, 10, 10), (0, 0, 90), (10, 10, 13), (0, 0, 90)),
    ("P2", 3, (10, 10, 10), (0, 0, 90), (10, 10, 12), (0, 0, 94)),
]

# Worked by hand (not by armcal):
# P1: barycentre (2, 0, 0) → AP = (3, −4, 0), AP_P = 5. l = √2, √2, 2; l̄ = (2 + 2√2)/3;
#     l − l̄ = d, d, −2d with d = (√2 − 2)/3, so S_l = √(6d²/2) = (2 − √2)/√3;
#     RP_l = (2 + 2√2)/3 + √3 (2 − √2).
#     a − a_c wrapped: −1, +1, 0 → AP_a = 0, S_a = 1, RP_a = 3; b: 1, 2, 3 → AP_b = 2, RP_b = 3;
#     c: 0, 0, 3 → AP_c = 1, S_c = √3, RP_c = 3√3.
# P2: barycentre (10, 10, 12) → AP = (0, 0, 2), AP_P = 2. l = 1, 1, 0; l̄ = 2/3, S_l = 1/√3,
#     RP_l = 2/3 + √3. a, b constant 0 → AP = RP = 0; c − c_c: −1, 0, 4 → AP_c = 1, S_c = √7,
#     RP_c = 3√7.
EXPECTED = {
    "P1": dict(AP_P=5.0, AP_x=3.0, AP_y=-4.0, AP_z=0.0, RP_l=(2 + 2 * math.sqrt(2)) / 3 + math.sqrt(3) * (2 - math.sqrt(2)),
               AP_a=0.0, AP_b=2.0, AP_c=1.0, RP_a=3.0, RP_b=3.0, RP_c=3 * math.sqrt(3), n=3),
    "P2": dict(AP_P=2.0, AP_x=0.0, AP_y=0.0, AP_z=2.0, RP_l=2 / 3 + math.sqrt(3),
               AP_a=0.0, AP_b=0.0, AP_c=1.0, RP_a=0.0, RP_b=0.0, RP_c=3 * math.sqrt(7), n=3),
}
ANGLES = ("AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")


def hand_table(orientation=True) -> pd.DataFrame:
    rows = []
    for pose, cycle, pc, ac, p, a in HAND:
        row = {"pose": pose, "cycle": cycle, "x_cmd": pc[0], "y_cmd": pc[1], "z_cmd": pc[2], "x": p[0], "y": p[1], "z": p[2]}
        if orientation:
            row.update(dict(zip(("qw_cmd", "qx_cmd", "qy_cmd", "qz_cmd"), _quat_wxyz(ac))))
            row.update(dict(zip(("qw", "qx", "qy", "qz"), _quat_wxyz(a))))
        rows.append(row)
    return pd.DataFrame(rows)


def _assert_expected(poses: dict, orientation=True):
    assert list(poses) == ["P1", "P2"]
    for name, want in EXPECTED.items():
        got = poses[name].to_dict()
        for k, v in want.items():
            if k in ANGLES and not orientation:
                assert got[k] is None, (name, k)
            else:
                assert got[k] == pytest.approx(v, abs=1e-9), (name, k)


def test_hand_worked_values():
    rep = iso9283_report(hand_table())
    assert list(rep) == [""]
    _assert_expected(rep[""])


def test_position_only_gives_null_angles():
    _assert_expected(iso9283_report(hand_table(orientation=False))[""], orientation=False)
    d = report_to_dict(iso9283_report(hand_table(orientation=False)))
    assert d["poses"]["P1"]["AP_a"] is None and d["poses"]["P1"]["RP_l"] == pytest.approx(EXPECTED["P1"]["RP_l"])


def test_frames_map_attained_poses_into_the_base_frame():
    df = hand_table()
    B = np.eye(4)
    B[:3, :3] = Rotation.from_euler("xyz", [2.0, -1.0, 130.0], degrees=True).as_matrix()
    B[:3, 3] = [2500.0, -800.0, -300.0]
    geo = GeometricModel(load_robot("staubli_tx2_90l"), {"s1": B}, {"default": np.eye(4)})
    c = check_cycles(df)
    P, R = geo.to_tracker(c["P"], c["R"], "s1")
    quat = np.array([_quat_wxyz(r) for r in Rotation.from_matrix(R).as_euler("xyz", degrees=True)])
    df[["x", "y", "z"]] = P
    df[["qw", "qx", "qy", "qz"]] = quat
    df["session"] = "s1"
    _assert_expected(iso9283_report(df, geo)[""])
    assert iso9283_report(df)[""]["P1"].AP_P > 1000.0  # without the mapping: tracker vs base frame


def test_command_groups_are_reported_apart():
    a, b = hand_table(), hand_table()
    b[["x", "y", "z"]] = b[["x_cmd", "y_cmd", "z_cmd"]].to_numpy() + np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0, 0]] * 2)
    a["command"], b["command"] = "nominal", "compensated"
    rep = iso9283_report(pd.concat([a, b], ignore_index=True))
    assert list(rep) == ["nominal", "compensated"]
    _assert_expected(rep["nominal"])
    assert rep["compensated"]["P1"].AP_P == pytest.approx(0.0, abs=1e-12)
    assert rep["compensated"]["P1"].RP_l == pytest.approx(0.2 / 3 + 3 * math.sqrt(1 / 300), abs=1e-12)  # l = .1, .1, 0
    d = report_to_dict(rep)
    assert set(d["commands"]) == {"nominal", "compensated"} and d["commands"]["nominal"]["poses"]["P2"]["n"] == 3


def _drop(df, col):
    return df.drop(columns=[col])


def _nan(df):
    df = df.copy()
    df.loc[2, "y"] = np.nan
    return df


def _long_quat(df):
    df = df.copy()
    df.loc[1, ["qw", "qx", "qy", "qz"]] *= 1.1
    return df


def _one_cycle(df):
    return df[~((df["pose"] == "P2") & (df["cycle"] > 1))]


def _twice(df):
    df = df.copy()
    df.loc[1, "cycle"] = 1
    return df


@pytest.mark.parametrize(
    "spoil, words",
    [
        (lambda d: _drop(d, "z_cmd"), "missing column(s) z_cmd"),
        (lambda d: _drop(d, "cycle"), "missing column(s) cycle"),
        (_nan, "row 3: x, y, z has a missing"),
        (_long_quat, "row 2: quaternion (qw, qx, qy, qz) has norm 1.1"),
        (lambda d: _drop(d, "qx"), "qw, qx, qy, qz are missing"),
        (_one_cycle, "pose P2 has 1 cycle"),
        (_twice, "pose P1 cycle 1 is listed twice"),
    ],
)
def test_bad_input_is_one_clear_error(spoil, words):
    with pytest.raises(DataError) as exc:
        iso9283_report(spoil(hand_table()), source="f.csv")
    assert words in str(exc.value) and "\n" not in str(exc.value)


def test_cli_table_json_and_errors(tmp_path, capsys):
    f = tmp_path / "cycles.csv"
    hand_table().to_csv(f, index=False)
    assert main(["iso9283", str(f)]) == 0
    out = capsys.readouterr().out
    assert "P1" in out and "5.0000" in out
    assert main(["iso9283", str(f), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["poses"]["P1"]["AP_P"] == pytest.approx(5.0) and d["poses"]["P2"]["RP_c"] == pytest.approx(3 * math.sqrt(7))
    bad = tmp_path / "bad.csv"
    _nan(hand_table()).to_csv(bad, index=False)
    assert main(["iso9283", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("armcal: error: ") and "x, y, z" in err and err.count("\n") == 1
    assert main(["iso9283", str(tmp_path / "none.csv")]) == 2
    assert "file not found" in capsys.readouterr().err


def test_cube_poses_follow_the_standard():
    names, P = cube_poses([600.0, 0.0, 0.0], 400.0)
    assert names == ["P1", "P2", "P3", "P4", "P5"]
    assert P[0] == pytest.approx([600.0, 0.0, 0.0])
    corners = np.array([[400, -200, 200], [800, 200, 200], [800, 200, -200], [400, -200, -200]], dtype=float)
    # 10 % of the diagonal plane's diagonal (edge · √3) from each corner, on the plane x − y = 600
    assert np.linalg.norm(P[1:] - corners, axis=1) == pytest.approx(np.full(4, 0.1 * 400 * math.sqrt(3)))
    assert P[:, 0] - P[:, 1] == pytest.approx(np.full(5, 600.0))


@pytest.fixture(scope="module")
def virtual_arm():
    return simulate(load_robot("staubli_tx2_90l"), "realistic", 300, seed=0)


def test_cube_test_nominal_and_noise_free(virtual_arm):
    _, truth = virtual_arm
    df = cube_test(truth, cycles=3, seed=1)
    assert len(df) == 15 and set(df["command"]) == {"nominal"}
    assert list(df["pose"][:5]) == ["P1", "P2", "P3", "P4", "P5"] and list(df["cycle"][:6]) == [1, 1, 1, 1, 1, 2]
    rep = iso9283_report(df, truth_frames(truth))["nominal"]
    assert all(0.01 < r.RP_l < 0.2 for r in rep.values())  # repeatability of the arm + tracker noise
    assert all(0.2 < r.AP_P < 5.0 for r in rep.values())  # the uncalibrated arm: a millimetre or so
    quiet = iso9283_report(cube_test(truth, cycles=2, seed=1, noise=False), truth_frames(truth))["nominal"]
    assert all(r.RP_l < 1e-9 for r in quiet.values())
    assert quiet["P1"].AP_P == pytest.approx(rep["P1"].AP_P, abs=0.1)


def test_cube_test_compensated_through_the_cli(virtual_arm, tmp_path, capsys):
    from armcal.calibrator import Calibrator

    meas, truth = virtual_arm
    cal = Calibrator("staubli_tx2_90l", method="lm", seed=0).fit(meas)
    cal.save(tmp_path / "lm")
    save_truth(truth, tmp_path / "arm.truth.json")
    out = tmp_path / "iso.csv"
    rc = main(["simulate", "--protocol", "iso9283", "--truth", str(tmp_path / "arm.truth.json"), "--model", str(tmp_path / "lm"), "--cycles", "4", "--out", str(out)])
    assert rc == 0
    capsys.readouterr()
    assert main(["iso9283", str(out), "--model", str(tmp_path / "lm"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)["commands"]
    nom, comp = d["nominal"]["poses"], d["compensated"]["poses"]
    assert set(nom) == set(comp) == {"P1", "P2", "P3", "P4", "P5"} and nom["P1"]["n"] == 4
    assert np.mean([comp[p]["AP_P"] for p in comp]) < 0.5 * np.mean([nom[p]["AP_P"] for p in nom])
    assert main(["simulate", "--protocol", "iso9283", "--out", str(tmp_path / "x.csv")]) == 2
    assert "needs --truth" in capsys.readouterr().err


def test_cube_test_of_an_arm_from_a_robot_file(tmp_path, capsys):
    """A virtual arm built from a robot file (not a built-in robot) plays the cube test: its truth
    file keeps the nominal robot, whose own kinematics choose the cube; a given cube out of reach
    is refused with its reason."""
    from helpers import KR6_LIKE_TOML

    from armcal.errors import ArmcalError
    from armcal.simulate import load_truth

    path = tmp_path / "kr6_like.toml"
    path.write_text(KR6_LIKE_TOML)
    arm = load_robot(path)
    rc = main(["simulate", "--robot", str(path), "--protocol", "realistic", "--n", "50", "--out", str(tmp_path / "m.csv")])
    assert rc == 0
    truth = load_truth(tmp_path / "m.truth.json")
    assert truth.nominal_robot == arm
    out = tmp_path / "iso.csv"
    capsys.readouterr()
    assert main(["simulate", "--protocol", "iso9283", "--truth", str(tmp_path / "m.truth.json"), "--cycles", "3", "--out", str(out)]) == 0
    df = pd.read_csv(out)
    rep = iso9283_report(df, truth_frames(truth))["nominal"]
    assert set(rep) == {"P1", "P2", "P3", "P4", "P5"} and all(0.01 < r.AP_P < 5.0 for r in rep.values())
    with pytest.raises(ArmcalError, match="is not reached in one configuration.*choose a smaller cube"):
        cube_test(truth, cycles=2, edge_mm=3000.0, centre_mm=[600.0, 0.0, 400.0])
