"""Measurement files: native format, layouts, validation messages, writers, Series C."""

from __future__ import annotations

import math
import warnings
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from armcal.data import (
    DataWarning,
    Targets,
    builtin_layouts,
    check_enough_poses,
    check_joint_limits,
    read_joint_file,
    read_measurements,
    read_target_file,
    write_measurements,
    write_poses,
    write_table,
)
from armcal.errors import DataError
from armcal.data.measurements import Measurements
from armcal.model.robot import load_robot

Q_COLS = [f"q{i}" for i in range(1, 7)]
R_COLS = [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]


def _series_c() -> Path | None:
    """Series C from shared/data beside the repository (or beside a CI clone), else None."""
    here = Path(__file__).resolve().parent
    for d in [here, *here.parents]:
        cand = d / "shared" / "data" / "ipa-robot-accuracy"
        if cand.is_dir():
            f = cand / "Series_C" / "measurements_random_poses.csv"
            return f if f.is_file() else None
    return None


SERIES_C = _series_c()
needs_series_c = pytest.mark.skipif(SERIES_C is None, reason="shared/data/ipa-robot-accuracy/Series_C not found beside the repository")


def _campaign(n=20, seed=0, orientation=True):
    """Random native-format frame (joints in degrees) and the scipy rotations used for it."""
    rng = np.random.default_rng(seed)
    q_deg = rng.uniform(-170.0, 170.0, size=(n, 6))
    pos = rng.uniform(-1500.0, 1500.0, size=(n, 3))
    df = pd.DataFrame(q_deg, columns=Q_COLS)
    df[["x", "y", "z"]] = pos
    rot = Rotation.random(n, rng=np.random.default_rng(seed + 1)) if orientation else None
    return df, q_deg, pos, rot


def _with_quat(df, rot):
    xyzw = rot.as_quat()  # scipy: scalar last
    out = df.copy()
    out["qw"], out["qx"], out["qy"], out["qz"] = xyzw[:, 3], xyzw[:, 0], xyzw[:, 1], xyzw[:, 2]
    return out


def _err(tmp_path, text, name="m.csv", **kw) -> str:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(DataError) as ei:
        read_measurements(p, **kw)
    msg = str(ei.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------- native format


def test_quaternion_csv_matches_scipy(tmp_path):
    df, q_deg, pos, rot = _campaign()
    p = tmp_path / "m.csv"
    _with_quat(df, rot).to_csv(p, index=False)
    m = read_measurements(p)
    np.testing.assert_allclose(m.q, np.radians(q_deg), atol=1e-12)
    np.testing.assert_allclose(m.position, pos, atol=1e-9)
    np.testing.assert_allclose(m.rotation, rot.as_matrix(), atol=1e-12)
    assert list(m.session) == ["default"] * len(df) and m.sessions == ["default"]
    assert m.extra.shape == (len(df), 0)


def test_matrix_columns_match_scipy(tmp_path):
    df, _, _, rot = _campaign(seed=3)
    M = rot.as_matrix()
    df[R_COLS] = M.reshape(-1, 9)  # row-major r11 r12 r13 r21 …
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    m = read_measurements(p)
    np.testing.assert_allclose(m.rotation, M, atol=1e-12)


def test_slightly_off_matrix_is_projected(tmp_path):
    df, _, _, rot = _campaign(seed=4)
    M = rot.as_matrix() + np.random.default_rng(9).normal(scale=1e-5, size=(len(df), 3, 3))
    df[R_COLS] = M.reshape(-1, 9)
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    R = read_measurements(p).rotation
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R, rot.as_matrix(), atol=1e-4)


@pytest.mark.parametrize("kind", ["skewed", "reflection"])
def test_non_rotation_matrix_rejected_with_row(tmp_path, kind):
    df, _, _, rot = _campaign(seed=5)
    M = rot.as_matrix()
    if kind == "skewed":
        M[6] = M[6] @ np.diag([1.0, 1.0, 1.1])
    else:
        M[6] = M[6] @ np.diag([1.0, 1.0, -1.0])
    df[R_COLS] = M.reshape(-1, 9)
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match=r"row 7: r11…r33 is not a rotation"):
        read_measurements(p)


def test_quaternion_norm_tolerance(tmp_path):
    df, _, _, rot = _campaign(seed=6)
    good = _with_quat(df, rot)
    good.loc[2, ["qw", "qx", "qy", "qz"]] *= 1.0005  # inside 1e-3: normalised silently
    p = tmp_path / "m.csv"
    good.to_csv(p, index=False)
    np.testing.assert_allclose(read_measurements(p).rotation, rot.as_matrix(), atol=1e-12)
    bad = _with_quat(df, rot)
    bad.loc[4, ["qw", "qx", "qy", "qz"]] *= 1.01
    bad.to_csv(p, index=False)
    with pytest.raises(DataError, match=r"row 5: quaternion .* norm 1\.01"):
        read_measurements(p)


def test_degrees_and_radians_give_the_same_joints(tmp_path):
    df, q_deg, _, _ = _campaign(orientation=False)
    p_deg, p_rad = tmp_path / "d.csv", tmp_path / "r.csv"
    df.to_csv(p_deg, index=False)
    df_rad = df.copy()
    df_rad[Q_COLS] = np.radians(q_deg)
    df_rad.to_csv(p_rad, index=False)
    a = read_measurements(p_deg)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = read_measurements(p_rad, joint_units="rad")
    np.testing.assert_allclose(a.q, b.q, atol=1e-12)
    assert a.rotation is None and not a.has_orientation


def test_session_target_and_extra_columns(tmp_path):
    df, _, _, _ = _campaign(n=12, orientation=False)
    df["session"] = ["01"] * 6 + ["2"] * 6
    df["target"] = ["smr_a", "smr_b"] * 6
    df["temperature"] = np.linspace(20.0, 21.0, 12)
    df["note"] = ["ok"] * 12
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    m = read_measurements(p)
    assert m.sessions == ["01", "2"] and m.targets == ["smr_a", "smr_b"]
    assert list(m.extra.columns) == ["temperature", "note"]
    np.testing.assert_allclose(m.extra["temperature"], df["temperature"])


def test_semicolon_separator_is_detected(tmp_path):
    df, q_deg, _, _ = _campaign(n=5, orientation=False)
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False, sep=";")
    np.testing.assert_allclose(read_measurements(p).q, np.radians(q_deg), atol=1e-12)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".pq", ".txt"])
@pytest.mark.parametrize("orientation", [True, False])
def test_write_read_round_trip(tmp_path, suffix, orientation):
    rng = np.random.default_rng(11)
    n = 15
    rot = Rotation.random(n, rng=rng).as_matrix() if orientation else None
    meas = Measurements(
        q=rng.uniform(-3.0, 3.0, (n, 6)),
        position=rng.uniform(-2000.0, 2000.0, (n, 3)),
        rotation=rot,
        session=["a"] * 7 + ["b"] * 8,
        target=["t1", "t2", "t3"] * 5,
        extra=pd.DataFrame({"temp": rng.normal(21.0, 0.1, n), "label": [f"p{i}" for i in range(n)]}),
    )
    p = tmp_path / f"m{suffix}"
    write_measurements(meas, p)
    cols = list(pd.read_parquet(p).columns) if suffix in (".parquet", ".pq") else list(pd.read_csv(p, nrows=0).columns)
    head = Q_COLS + ["x", "y", "z"] + (["qw", "qx", "qy", "qz"] if orientation else [])
    assert cols == head + ["session", "target", "temp", "label"]
    back = read_measurements(p)
    np.testing.assert_allclose(back.q, meas.q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.position, meas.position, atol=1e-9, rtol=0)
    if orientation:
        np.testing.assert_allclose(back.rotation, meas.rotation, atol=1e-9, rtol=0)
    else:
        assert back.rotation is None
    assert list(back.session) == list(meas.session) and list(back.target) == list(meas.target)
    np.testing.assert_allclose(back.extra["temp"], meas.extra["temp"], atol=1e-12)
    assert list(back.extra["label"]) == list(meas.extra["label"])
    assert [f.name for f in tmp_path.iterdir()] == [p.name]  # no temporary left behind


def test_round_trip_in_radians(tmp_path):
    rng = np.random.default_rng(2)
    meas = Measurements(q=rng.uniform(-3, 3, (4, 6)), position=rng.uniform(-900, 900, (4, 3)))
    p = tmp_path / "m.csv"
    write_measurements(meas, p, joint_units="rad")
    np.testing.assert_allclose(pd.read_csv(p)[Q_COLS].to_numpy(), meas.q, atol=1e-12)
    np.testing.assert_allclose(read_measurements(p, joint_units="rad").q, meas.q, atol=1e-12)


def test_degrees_read_from_a_file_are_written_as_they_were(tmp_path):
    """A joint value read as 15.0 deg is written as 15.0, not 14.999999999999998 (degrees → rad →
    degrees), and the written file reads back to the same radians bit for bit."""
    src = tmp_path / "in.csv"
    degs = [15.0, -30.5, 0.1, 33.333, 90.0, 179.99999]
    pd.DataFrame({**{c: [v] for c, v in zip(Q_COLS, degs)}, "x": [1.0], "y": [2.0], "z": [3.0]}).to_csv(src, index=False)
    meas = read_measurements(src)
    assert float(np.degrees(meas.q[0, 0])) != 15.0  # the naive conversion's artefact, which the writer must not show
    out = tmp_path / "out.csv"
    write_measurements(meas, out)
    row = out.read_text().splitlines()[1].split(",")
    assert row[:6] == ["15.0", "-30.5", "0.1", "33.333", "90.0", "179.99999"]
    assert np.array_equal(read_measurements(out).q, meas.q)


def test_write_poses_columns_and_quaternions(tmp_path):
    rng = np.random.default_rng(5)
    P = rng.uniform(-1000, 1000, (6, 3))
    rot = Rotation.random(6, rng=rng)
    extra = pd.DataFrame({"id": np.arange(6), "q1": np.zeros(6)})
    p = tmp_path / "pred.csv"
    write_poses(p, P, rot.as_matrix(), extra=extra)
    out = pd.read_csv(p)
    assert list(out.columns) == ["id", "q1", "x", "y", "z", "qw", "qx", "qy", "qz"]
    np.testing.assert_allclose(out[["x", "y", "z"]].to_numpy(), P, atol=1e-9)
    xyzw = rot.as_quat()
    ref = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    ref *= np.where(ref[:, :1] < 0, -1.0, 1.0)  # armcal writes w >= 0
    np.testing.assert_allclose(out[["qw", "qx", "qy", "qz"]].to_numpy(), ref, atol=1e-12)
    write_poses(tmp_path / "pos.parquet", P)
    assert list(pd.read_parquet(tmp_path / "pos.parquet").columns) == ["x", "y", "z"]
    with pytest.raises(DataError, match=r"shape \(N, 3\)"):
        write_poses(tmp_path / "bad.csv", P[:, :2])


def test_write_table_formats_and_bad_extension(tmp_path):
    df = pd.DataFrame({"a": [1.5, 2.5], "b": ["u", "v"]})
    write_table(df, tmp_path / "t.csv")
    write_table(df, tmp_path / "t.parquet")
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "t.csv"), df, check_dtype=False)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), df, check_dtype=False)
    with pytest.raises(DataError, match=r"writes tables as \.csv or \.parquet"):
        write_table(df, tmp_path / "t.xlsx")
    assert not (tmp_path / "t.xlsx").exists()
    with pytest.raises(DataError, match=r"unsupported file type '\.xls'"):
        write_table(df, tmp_path / "t.xls")


# --------------------------------------------------------------------------- errors


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DataError, match="file not found"):
        read_measurements(tmp_path / "nope.csv")
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(DataError, match="not a file"):
        read_measurements(tmp_path / "d.csv")


def test_unsupported_extension(tmp_path):
    assert "unsupported file type '.xls'" in _err(tmp_path, "q1\n", name="m.xls")
    assert "not a readable spreadsheet" in _err(tmp_path, "q1\n", name="m.xlsx")


def test_unreadable_files(tmp_path):
    p = tmp_path / "m.csv"
    p.write_bytes(b"q1,q2\n\x80\x81\xfe,1\n")
    with pytest.raises(DataError, match="UTF-8"):
        read_measurements(p)
    pq = tmp_path / "m.parquet"
    pq.write_bytes(b"this is not parquet")
    with pytest.raises(DataError, match="not a readable Parquet file"):
        read_measurements(pq)


def test_empty_file_and_header_only(tmp_path):
    assert "empty file" in _err(tmp_path, "")
    assert "empty file" in _err(tmp_path, "\n\n")
    header = ",".join(Q_COLS + ["x", "y", "z"]) + "\n"
    assert "no data rows" in _err(tmp_path, header)
    empty = pd.DataFrame({c: pd.Series([], dtype=float) for c in Q_COLS + ["x", "y", "z"]})
    empty.to_parquet(tmp_path / "e.parquet")
    with pytest.raises(DataError, match="no data rows"):
        read_measurements(tmp_path / "e.parquet")


def test_duplicate_header(tmp_path):
    text = ",".join(Q_COLS + ["x", "y", "z", "x"]) + "\n" + ",".join(["1"] * 10) + "\n"
    msg = _err(tmp_path, text)
    assert "duplicate column name(s) 'x'" in msg


def test_missing_columns_named_with_layout_hint(tmp_path):
    text = "q1,q2,q3,q4,q5,q6,x,y,temp\n" + ",".join(["1"] * 9) + "\n"
    msg = _err(tmp_path, text)
    assert "missing required column(s) z" in msg
    assert "found: q1, q2, q3, q4, q5, q6, x, y, temp" in msg
    assert "--layout" in msg and "ipa-series-c" in msg
    other = "joint_a,joint_b,pos_x\n1,2,3\n"
    msg = _err(tmp_path, other)
    assert "q1, q2, q3, q4, q5, q6, x, y, z" in msg and "joint_a" in msg


@pytest.mark.parametrize("qcols", [["q1", "q2", "q4"], ["q1"], [f"q{i}" for i in range(1, 14)]])
def test_joint_columns_with_a_gap_or_out_of_range_are_refused(tmp_path, qcols):
    cols = qcols + ["x", "y", "z"]
    msg = _err(tmp_path, ",".join(cols) + "\n" + ",".join(["1"] * len(cols)) + "\n")
    assert "expected joint columns q1…qN (one per joint, N from 2 to 12, none left out)" in msg and f"found {len(qcols)}" in msg


@pytest.mark.parametrize("n", [4, 5, 7])
def test_n_joint_columns_read_and_write_back(tmp_path, n):
    from armcal.data.tables import write_measurements

    rng = np.random.default_rng(n)
    df = pd.DataFrame(rng.uniform(-90, 90, (12, n)).round(3), columns=[f"q{i}" for i in range(1, n + 1)])
    df[["x", "y", "z"]] = rng.uniform(-900, 900, (12, 3))
    df.to_csv(tmp_path / "m.csv", index=False)
    meas = read_measurements(tmp_path / "m.csv")
    assert meas.q.shape == (12, n)
    np.testing.assert_array_equal(meas.q, np.radians(df[[f"q{i}" for i in range(1, n + 1)]].to_numpy()))
    write_measurements(meas, tmp_path / "back.csv")
    np.testing.assert_array_equal(read_measurements(tmp_path / "back.csv").q, meas.q)


def test_a_robot_with_other_joints_than_the_file_is_one_line(tmp_path):
    from armcal.model.robot import load_robot

    cols = [f"q{i}" for i in range(1, 7)] + ["x", "y", "z"]
    (tmp_path / "m.csv").write_text(",".join(cols) + "\n" + ",".join(["1"] * 9) + "\n")
    with pytest.raises(DataError, match=r"the file has 6 joint columns \(q1, q2, q3, q4, q5, q6\) but the robot has 7 joints"):
        read_measurements(tmp_path / "m.csv", robot=load_robot("kuka_iiwa14_r820"))


def test_prismatic_joint_columns_are_millimetres(tmp_path):
    from armcal.data.tables import write_measurements
    from armcal.model.robot import load_robot

    robot = load_robot("staubli_tx2_90l_track")
    cols = [f"q{i}" for i in range(1, 8)] + ["x", "y", "z"]
    (tmp_path / "m.csv").write_text(",".join(cols) + "\n" + "1500.5,10,20,30,40,50,60,1,2,3\n")
    meas = read_measurements(tmp_path / "m.csv", robot=robot)
    assert meas.q[0, 0] == 1500.5  # mm, as written
    np.testing.assert_array_equal(meas.q[0, 1:], np.radians([10.0, 20, 30, 40, 50, 60]))
    write_measurements(meas, tmp_path / "back.csv", prismatic=robot.prismatic)
    assert pd.read_csv(tmp_path / "back.csv")["q1"][0] == 1500.5 and pd.read_csv(tmp_path / "back.csv")["q2"][0] == 10.0


@pytest.mark.parametrize(
    "extra_cols, expect",
    [
        (["qw", "qx"], "partial quaternion columns: found qw, qx but not qy, qz"),
        (["r11", "r12", "r13"], "partial rotation-matrix columns"),
        (["qw", "qx", "qy", "qz"] + R_COLS, "both quaternion"),
    ],
)
def test_partial_or_double_orientation(tmp_path, extra_cols, expect):
    cols = Q_COLS + ["x", "y", "z"] + extra_cols
    msg = _err(tmp_path, ",".join(cols) + "\n" + ",".join(["1"] * len(cols)) + "\n")
    assert expect in msg


@pytest.mark.parametrize(
    "cell, found",
    [("abc", "found 'abc'"), ("", "found an empty cell"), ("nan", "found an empty cell or NaN"), ("inf", "found 'inf'")],
)
def test_bad_numbers_name_column_and_row(tmp_path, cell, found):
    df, _, _, _ = _campaign(n=8, orientation=False)
    df = df.astype(object)
    df.loc[5, "y"] = cell
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    with pytest.raises(DataError) as ei:
        read_measurements(p)
    msg = str(ei.value)
    assert "column 'y', row 6: expected a finite number" in msg and found in msg


def test_bad_joint_units_argument(tmp_path):
    df, _, _, _ = _campaign(n=3, orientation=False)
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError, match="joint_units must be 'deg' or 'rad'"):
        read_measurements(tmp_path / "m.csv", joint_units="grad")


# --------------------------------------------------------------------------- warnings


def test_radian_warning(tmp_path):
    df, q_deg, _, _ = _campaign(n=12, orientation=False)
    df[Q_COLS] = np.radians(q_deg)  # radians in a file read as degrees
    p = tmp_path / "m.csv"
    df.to_csv(p, index=False)
    with pytest.warns(DataWarning, match="look like radians"):
        read_measurements(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_measurements(p, joint_units="rad")  # declared correctly: no warning
        df.iloc[:9].to_csv(p, index=False)  # fewer than 10 rows: too few to judge
        read_measurements(p)
        df[Q_COLS] = q_deg
        df.to_csv(p, index=False)
        read_measurements(p)


def test_degree_values_declared_radians_warn(tmp_path):
    df, _, _, _ = _campaign(n=12, orientation=False)
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.warns(DataWarning, match=r"look like degrees: pass --joint-units deg"):
        read_measurements(tmp_path / "m.csv", joint_units="rad")
    cols, rows = _series_c_like(n=12)  # a layout that declares radians: --joint-units does not override it, the layout's units do
    rows[:, :6] = np.degrees(rows[:, :6])
    (tmp_path / "s.csv").write_text("\n".join([";".join(cols)] + [";".join(["x"] + [f"{v:.15g}".replace(".", ",") for v in r]) for r in rows]) + "\n")
    with pytest.warns(DataWarning, match=r"look like degrees: set units = 'deg' under \[joints\] in layout ipa-series-c"):
        read_measurements(tmp_path / "s.csv", layout="ipa-series-c")


def test_metre_warning(tmp_path):
    df, _, pos, _ = _campaign(n=12, orientation=False)
    df[["x", "y", "z"]] = pos / 1000.0
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.warns(DataWarning, match="look like metres"):
        read_measurements(tmp_path / "m.csv")


def test_check_joint_limits():
    robot = load_robot("ur10")  # ±360° on every joint
    q = np.zeros((10, 6))
    q[[1, 4, 7], 1] = np.radians(400.0)
    q[4, 4] = np.radians(-361.0)
    meas = Measurements(q=q, position=np.zeros((10, 3)))
    with pytest.warns(DataWarning, match=r"3 of 10 rows .* joint 2 \(3 rows\), joint 5 \(1 rows\)"):
        assert check_joint_limits(meas, robot) == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_joint_limits(meas.subset([0, 2, 3]), robot) == 0


def test_check_enough_poses():
    rng = np.random.default_rng(0)
    pos_only = Measurements(q=rng.normal(size=(10, 6)), position=rng.normal(size=(10, 3)))
    with pytest.raises(DataError, match=r"10 poses give 30 equations but the identification has 30 unknowns; measure at least 20 poses"):
        check_enough_poses(pos_only, 30)
    check_enough_poses(pos_only, 15)  # 30 equations = 2 × 15
    full = Measurements(q=pos_only.q, position=pos_only.position, rotation=np.broadcast_to(np.eye(3), (10, 3, 3)))
    check_enough_poses(full, 30)  # 60 equations
    with pytest.raises(DataError, match=r"60 equations but the base fit has 31 unknowns; measure at least 11 poses"):
        check_enough_poses(full, 31, what="the base fit")


# --------------------------------------------------------------------------- joint and target files


def test_read_joint_file(tmp_path):
    rng = np.random.default_rng(1)
    q_deg = rng.uniform(-90, 90, (5, 6))
    df = pd.DataFrame(q_deg, columns=Q_COLS)
    df.insert(0, "step", np.arange(5))
    df.to_csv(tmp_path / "j.csv", index=False)
    q, other = read_joint_file(tmp_path / "j.csv")
    np.testing.assert_allclose(q, np.radians(q_deg), atol=1e-12)
    assert list(other.columns) == ["step"]
    pd.DataFrame({"q1": [1.0]}).to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataError, match="expected joint columns q1…qN.*found 1: q1"):
        read_joint_file(tmp_path / "bad.csv")
    pd.DataFrame({"a1": [1.0]}).to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataError, match=r"missing required column\(s\) q1, q2, q3, q4, q5, q6"):
        read_joint_file(tmp_path / "bad.csv")


def test_read_target_file(tmp_path):
    rng = np.random.default_rng(8)
    rot = Rotation.random(4, rng=rng)
    pos = rng.uniform(-800, 800, (4, 3))
    df = pd.DataFrame(pos, columns=["x", "y", "z"])
    t = read_target_file(_write(tmp_path / "t.csv", df))
    assert isinstance(t, Targets) and t.rotation is None and t.q is None and len(t) == 4
    np.testing.assert_allclose(t.position, pos)
    q_deg = rng.uniform(-90, 90, (4, 6))
    full = _with_quat(df, rot)
    full[Q_COLS] = q_deg
    full["target"] = "tcp"
    t = read_target_file(_write(tmp_path / "t.parquet", full, parquet=True))
    np.testing.assert_allclose(t.rotation, rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t.q, np.radians(q_deg), atol=1e-12)
    assert list(t.target) == ["tcp"] * 4 and list(t.session) == ["default"] * 4


def _write(path, df, parquet=False):
    (df.to_parquet if parquet else df.to_csv)(path, index=False)
    return path


# --------------------------------------------------------------------------- layouts


def test_custom_layout(tmp_path):
    rng = np.random.default_rng(4)
    n = 6
    q = rng.uniform(-3, 3, (n, 6))
    pos_m = rng.uniform(-1.5, 1.5, (n, 3))
    rot = Rotation.random(n, rng=rng)
    xyzw = rot.as_quat()
    lines = ["J1;J2;J3;J4;J5;J6;PX;PY;PZ;QX;QY;QZ;QW;Probe;Stamp"]
    for i in range(n):
        vals = [*q[i], *pos_m[i], *xyzw[i]]
        lines.append(";".join(f"{v:.17g}".replace(".", ",") for v in vals) + f";P{i % 2};001")
    (tmp_path / "m.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "lay.toml").write_text(
        """
name = "test"
separator = ";"
decimal = ","
text_columns = ["Stamp"]
[joints]
columns = ["J1", "J2", "J3", "J4", "J5", "J6"]
units = "rad"
[position]
columns = ["PX", "PY", "PZ"]
units = "m"
[orientation]
form = "quaternion"
columns = ["QX", "QY", "QZ", "QW"]
order = "xyzw"
[target]
column = "Probe"
"""
    )
    m = read_measurements(tmp_path / "m.txt", layout=tmp_path / "lay.toml", joint_units="deg")  # layout units win
    np.testing.assert_allclose(m.q, q, atol=1e-12)
    np.testing.assert_allclose(m.position, pos_m * 1000.0, atol=1e-9)
    np.testing.assert_allclose(m.rotation, rot.as_matrix(), atol=1e-12)
    assert m.targets == ["P0", "P1"]
    assert list(m.extra.columns) == ["Stamp"] and list(m.extra["Stamp"]) == ["001"] * n


def _series_c_like(n=5, seed=11):
    """(columns, rows) of a small table in the columns of layout ipa-series-c (rad, mm, deg)."""
    rng = np.random.default_rng(seed)
    cols = ["Timestamp", "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
            "measurement_x", "measurement_y", "measurement_z", "measurement_rx", "measurement_ry", "measurement_rz"]
    rows = np.hstack([rng.uniform(-3, 3, (n, 6)), rng.uniform(-900, 900, (n, 3)), Rotation.random(n, rng=rng).as_euler("XYZ", degrees=True)])
    return cols, rows


def test_layout_file_saved_in_another_locale_reads_the_same(tmp_path):
    """A file of a layout's kind saved with ',' between fields and a decimal point (the layout
    says ';' and ','): the header splits into the layout's columns only with ',', so that is read."""
    cols, rows = _series_c_like()
    german = [";".join(cols)] + [";".join(["2,02011E+13"] + [f"{v:.15g}".replace(".", ",") for v in r]) for r in rows]
    english = [",".join(cols)] + [",".join(["2.02011E+13"] + [f"{v:.15g}" for v in r]) for r in rows]
    (tmp_path / "de.csv").write_text("\n".join(german) + "\n")
    (tmp_path / "en.csv").write_text("\n".join(english) + "\n")
    de = read_measurements(tmp_path / "de.csv", layout="ipa-series-c")
    en = read_measurements(tmp_path / "en.csv", layout="ipa-series-c")
    np.testing.assert_allclose(de.q, rows[:, :6], atol=1e-12)
    for a in ("q", "position", "rotation"):
        np.testing.assert_array_equal(getattr(en, a), getattr(de, a))
    (tmp_path / "tab.csv").write_text("\n".join(line.replace(",", "\t") for line in english) + "\n")
    np.testing.assert_array_equal(read_measurements(tmp_path / "tab.csv", layout="ipa-series-c").position, de.position)


def test_column_names_in_another_case_read_the_same(tmp_path):
    """A file whose header spells the layout's (or the native format's) column names in another
    case reads as the original; a name spelt twice is ambiguous and reported missing, and a file
    read with a layout that does not follow it is told so, not told to pass a layout."""
    cols, rows = _series_c_like()
    body = [";".join(["x"] + [f"{v:.15g}".replace(".", ",") for v in r]) for r in rows]
    (tmp_path / "a.csv").write_text("\n".join([";".join(cols)] + body) + "\n")
    (tmp_path / "b.csv").write_text("\n".join([";".join(c.upper() for c in cols)] + body) + "\n")
    a, b = (read_measurements(tmp_path / f, layout="ipa-series-c") for f in ("a.csv", "b.csv"))
    for attr in ("q", "position", "rotation"):
        np.testing.assert_array_equal(getattr(b, attr), getattr(a, attr))
    assert list(b.extra.columns) == ["Timestamp"]
    twice = [cols[0], "Measurement_X"] + [c.upper() if c == "measurement_x" else c for c in cols[1:]]
    (tmp_path / "c.csv").write_text("\n".join([";".join(twice)] + [";".join(line.split(";")[:1] + ["1"] + line.split(";")[1:]) for line in body]) + "\n")
    with pytest.raises(DataError, match=r"missing required column\(s\) measurement_x \(layout ipa-series-c\).*does not follow layout ipa-series-c"):
        read_measurements(tmp_path / "c.csv", layout="ipa-series-c")
    df, q_deg, pos, rot = _campaign(n=6)
    quat = _with_quat(df, rot)
    quat.to_csv(tmp_path / "n.csv", index=False)
    quat.rename(columns=str.upper).to_csv(tmp_path / "N.csv", index=False)
    lower, upper = read_measurements(tmp_path / "n.csv"), read_measurements(tmp_path / "N.csv")
    for attr in ("q", "position", "rotation"):
        np.testing.assert_array_equal(getattr(upper, attr), getattr(lower, attr))
    spaced = [c.replace("_", "  ") if c.startswith("measurement") else c for c in cols]  # a tracker's "measurement  x"
    (tmp_path / "s.csv").write_text("\n".join([";".join(spaced)] + body) + "\n")
    layout = tmp_path / "spaced.toml"
    layout.write_text(resources.files("armcal.data.layouts").joinpath("ipa_series_c.toml").read_text().replace("measurement_", "measurement "))
    s = read_measurements(tmp_path / "s.csv", layout=layout)  # the layout's one space matches the file's two
    for attr in ("q", "position", "rotation"):
        np.testing.assert_array_equal(getattr(s, attr), getattr(a, attr))


def test_rows_with_lost_readings_are_an_error_or_left_out(tmp_path):
    """An empty measurement cell is an error that says how to go on; with missing='skip' the row
    is left out with a warning naming it, and every later message and ``file_row`` still counts
    the file's rows."""
    df, q_deg, pos, rot = _campaign(n=12)
    quat = _with_quat(df, rot)
    quat.loc[2, "x"] = np.nan  # file rows 3 and 6 lost their readings
    quat.loc[5, "qw"] = np.nan
    quat.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError, match=r"column 'x', row 3: expected a finite number, found an empty cell or NaN; fill it in or remove the row \(or pass --skip-missing"):
        read_measurements(tmp_path / "m.csv")
    with pytest.raises(DataError, match=r"row 3: expected a finite number, found an empty cell or NaN; fill it in or remove the row$"):
        read_target_file(tmp_path / "m.csv")  # targets are not measurements: no rows are left out of a program
    with pytest.warns(DataWarning, match=r"2 of 12 rows have an empty measurement cell and are left out \(rows 3, 6\)"):
        m = read_measurements(tmp_path / "m.csv", missing="skip")
    keep = np.setdiff1d(np.arange(12), [2, 5])
    np.testing.assert_allclose(m.position, pos[keep])
    np.testing.assert_allclose(m.rotation, rot.as_matrix()[keep], atol=1e-12)
    assert [m.file_row(i) for i in range(3)] == [1, 2, 4] and m.subset([2, 3]).file_row(1) == 5
    quat.loc[8, ["qw", "qx", "qy", "qz"]] = [2.0, 0.0, 0.0, 0.0]  # a bad quaternion after the rows left out: named by its file row
    quat.to_csv(tmp_path / "m.csv", index=False)
    with pytest.warns(DataWarning), pytest.raises(DataError, match=r"row 9: quaternion"):
        read_measurements(tmp_path / "m.csv", missing="skip")
    quat.loc[:, "x"] = np.nan
    quat.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError, match="every row has an empty cell"):
        read_measurements(tmp_path / "m.csv", missing="skip")


def test_layout_file_without_its_orientation_columns_is_position_only(tmp_path):
    """None of the layout's orientation columns in the file: position-only measurements, with a
    warning; some of them missing is an error naming them."""
    cols, rows = _series_c_like()
    keep = [i for i, c in enumerate(cols) if not c.startswith("measurement_r")]
    lines = [";".join(cols[i] for i in keep)] + [";".join(["x"] + [f"{r[i - 1]:.15g}".replace(".", ",") for i in keep[1:]]) for r in rows]
    (tmp_path / "p.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(DataWarning, match="none of the orientation columns of layout ipa-series-c.*position-only"):
        m = read_measurements(tmp_path / "p.csv", layout="ipa-series-c")
    assert m.rotation is None and not m.has_orientation
    np.testing.assert_allclose(m.position, rows[:, 6:9], atol=1e-9)
    part = [i for i, c in enumerate(cols) if c != "measurement_rz"]
    lines = [";".join(cols[i] for i in part)] + [";".join(["x"] + [f"{r[i - 1]:.15g}".replace(".", ",") for i in part[1:]]) for r in rows]
    (tmp_path / "q.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"missing required column\(s\) measurement_rz"):
        read_measurements(tmp_path / "q.csv", layout="ipa-series-c")


def test_empty_orientation_columns_are_position_only(tmp_path):
    """Orientation columns present but empty in every row (a position-only campaign written in a
    6-DoF template) read as position-only, with a warning; one empty cell among values is an error."""
    df, _, pos, rot = _campaign(n=6)
    quat = _with_quat(df, rot)
    for c in ("qw", "qx", "qy", "qz"):
        quat[c] = np.nan
    quat.to_csv(tmp_path / "m.csv", index=False)
    with pytest.warns(DataWarning, match=r"orientation columns \(qw, qx, qy, qz\) are empty in every row"):
        m = read_measurements(tmp_path / "m.csv")
    assert m.rotation is None and "qw" not in m.extra.columns
    np.testing.assert_allclose(m.position, pos)
    cols, rows = _series_c_like()
    lines = [";".join(cols)] + [";".join(["x"] + [f"{v:.15g}".replace(".", ",") for v in r[:9]] + ["", "", ""]) for r in rows]
    (tmp_path / "s.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(DataWarning, match="empty in every row"):
        assert read_measurements(tmp_path / "s.csv", layout="ipa-series-c").rotation is None
    one = _with_quat(df, rot)
    one.loc[2, "qx"] = np.nan
    one.to_csv(tmp_path / "one.csv", index=False)
    with pytest.raises(DataError, match=r"column 'qx', row 3: expected a finite number"):
        read_measurements(tmp_path / "one.csv")


@pytest.mark.parametrize("seq", ["XYZ", "xyz", "ZYX", "zxz"])
def test_euler_layout_matches_scipy(tmp_path, seq):
    rng = np.random.default_rng(7)
    rot = Rotation.random(5, rng=rng)
    ang = rot.as_euler(seq, degrees=True)
    df = pd.DataFrame(rng.uniform(-90, 90, (5, 6)), columns=Q_COLS)
    df[["x", "y", "z"]] = rng.uniform(-900, 900, (5, 3))
    df[["a", "b", "c"]] = ang
    df.to_csv(tmp_path / "m.csv", index=False)
    (tmp_path / "lay.toml").write_text(
        f'[joints]\ncolumns = {Q_COLS!r}\n[orientation]\nform = "euler"\ncolumns = ["a", "b", "c"]\nsequence = "{seq}"\n'.replace("'", '"')
    )
    m = read_measurements(tmp_path / "m.csv", layout=tmp_path / "lay.toml")
    np.testing.assert_allclose(m.rotation, rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(m.q, np.radians(df[Q_COLS].to_numpy()), atol=1e-12)


def test_rotation_vector_layout(tmp_path):
    """form = 'rotvec' reads a UR controller's rx, ry, rz (axis × angle, rad) for measurements and
    targets; its units must be given, and vectors that look like the other unit warn."""
    rng = np.random.default_rng(8)
    rot = Rotation.random(12, rng=rng)
    df = pd.DataFrame(rng.uniform(-90, 90, (12, 6)), columns=Q_COLS)
    df[["x", "y", "z"]] = rng.uniform(-900, 900, (12, 3))
    df[["rx", "ry", "rz"]] = rot.as_rotvec()
    df.to_csv(tmp_path / "m.csv", index=False)
    base = f'[joints]\ncolumns = {Q_COLS!r}\n[orientation]\nform = "rotvec"\ncolumns = ["rx", "ry", "rz"]\n'.replace("'", '"')
    (tmp_path / "rad.toml").write_text(base + 'units = "rad"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = read_measurements(tmp_path / "m.csv", layout=tmp_path / "rad.toml")
        t = read_target_file(tmp_path / "m.csv", layout=tmp_path / "rad.toml")
    np.testing.assert_allclose(m.rotation, rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t.rotation, rot.as_matrix(), atol=1e-12)
    (tmp_path / "deg.toml").write_text(base + 'units = "deg"\n')
    with pytest.warns(DataWarning, match=r"rotation vectors \(rx, ry, rz\) up to .* deg long; they look like radians: set units = 'rad'"):
        read_measurements(tmp_path / "m.csv", layout=tmp_path / "deg.toml")
    df[["rx", "ry", "rz"]] = rot.as_rotvec(degrees=True) * 3  # some vectors longer than a turn
    df.to_csv(tmp_path / "d.csv", index=False)
    with pytest.warns(DataWarning, match="they look like degrees: set units = 'deg'"):
        read_measurements(tmp_path / "d.csv", layout=tmp_path / "rad.toml")
    (tmp_path / "none.toml").write_text(base)
    with pytest.raises(DataError, match="units is required for form = 'rotvec'"):
        read_measurements(tmp_path / "m.csv", layout=tmp_path / "none.toml")


@pytest.mark.parametrize(
    "text, expect",
    [
        ('[joints]\ncolumns = ["a"]\n', "expected 2 to 12 joint column names"),
        ('colour = "red"\n[joints]\ncolumns = ["a","b","c","d","e","f"]\n', "unknown key(s) colour"),
        ('[joints]\ncolumns = ["a","b","c","d","e","f"]\nunits = "grad"\n', "[joints] units: expected one of 'deg', 'rad'"),
        ('[joints]\ncolumns = ["a","b","c","d","e","f"]\n[orientation]\nform = "euler"\ncolumns = ["u","v","w"]\nsequence = "XYQ"\n', "scipy Euler sequence"),
        ('[joints]\ncolumns = ["a","b","c","d","e","f"]\n[orientation]\nform = "quaternion"\ncolumns = ["u","v","w","k"]\norder = "wxyy"\n', "permutation of 'wxyz'"),
        ('[joints]\ncolumns = ["a","b","c","d","e","f"]\n[position]\ncolumns = ["a","y","z"]\n', "mapped to more than one quantity"),
        ("[joints\n", "not valid TOML"),
        ('name = "x"\n[joints]\nunits = "deg"\n', "[joints] columns is required"),
    ],
)
def test_bad_layouts(tmp_path, text, expect):
    (tmp_path / "lay.toml").write_text(text)
    df, _, _, _ = _campaign(n=3, orientation=False)
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError) as ei:
        read_measurements(tmp_path / "m.csv", layout=tmp_path / "lay.toml")
    assert expect in str(ei.value)


def test_unknown_layout_name(tmp_path):
    df, _, _, _ = _campaign(n=3, orientation=False)
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError, match=r"neither a built-in layout \(ipa-series-c, leica, spatial-analyzer\)"):
        read_measurements(tmp_path / "m.csv", layout="fanuc-xyz")


def test_layout_missing_columns_named(tmp_path):
    df, _, _, _ = _campaign(n=3, orientation=False)
    df.to_csv(tmp_path / "m.csv", index=False)
    with pytest.raises(DataError, match=r"missing required column\(s\) shoulder_pan_joint.*layout ipa-series-c"):
        read_measurements(tmp_path / "m.csv", layout="ipa-series-c")


# --------------------------------------------------------------------------- Series C


def test_builtin_layouts():
    assert "ipa-series-c" in builtin_layouts()


@pytest.fixture(scope="module")
def series_c():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return read_measurements(SERIES_C, layout="ipa-series-c")


def _fk_rotations(q):
    return load_robot("ur10").fk(q).numpy()[:, :3, :3]


def _pairs(n, k=1500, seed=0):
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, n, k), rng.integers(0, n, k)
    keep = i != j
    return i[keep], j[keep]


def _relative(R, i, j):
    """R_iᵀ·R_j: base frame and tool frame drop out of its rotation angle."""
    return np.einsum("nji,njk->nik", R[i], R[j])


def _angle_deg(M):
    return Rotation.from_matrix(M).magnitude() * 180.0 / math.pi


@needs_series_c
def test_series_c_loads(series_c):
    m = series_c
    assert m.n == 2773
    assert np.all(np.abs(m.q) <= 2 * math.pi + 1e-9)
    assert m.q.std(axis=0).min() > 0.05  # joints really move (rad)
    radius = np.linalg.norm(m.position, axis=1)
    assert 2000.0 < np.median(radius) < 5000.0  # the tracker stands metres away: mm
    np.testing.assert_allclose(np.linalg.det(m.rotation), 1.0, atol=1e-12)
    np.testing.assert_allclose(m.rotation.transpose(0, 2, 1) @ m.rotation, np.broadcast_to(np.eye(3), m.rotation.shape), atol=1e-12)
    assert "measurement_temperature" in m.extra.columns
    assert 15.0 < m.extra["measurement_temperature"].mean() < 30.0
    assert m.extra["Timestamp"].iloc[0] == "2,02011E+13"  # damaged column kept verbatim
    assert not {"shoulder_pan_joint", "measurement_x", "measurement_rx"} & set(m.extra.columns)
    np.testing.assert_allclose(m.q[0], [-3.14159, -1.5708, 0.0, -1.5708, 0.0, 0.0])
    np.testing.assert_allclose(m.position[0], [383.97123, -3240.7562, 201.72621])


@needs_series_c
def test_series_c_euler_convention_relative_angles(series_c, tmp_path):
    """Angle of R_iᵀR_j from the tracker equals that of the nominal UR10 FK (base/tool cancel)."""
    m = series_c
    i, j = _pairs(m.n)
    ref = _angle_deg(_relative(_fk_rotations(m.q), i, j))
    diff = np.abs(_angle_deg(_relative(m.rotation, i, j)) - ref)
    assert np.median(diff) < 0.1 and np.mean(diff < 0.1) > 0.8
    # The test can fail: the extrinsic reading of the same angles is off by degrees.
    text = resources.files("armcal.data").joinpath("layouts", "ipa_series_c.toml").read_text(encoding="utf-8")
    (tmp_path / "wrong.toml").write_text(text.replace('sequence = "XYZ"', 'sequence = "xyz"'))
    wrong = read_measurements(SERIES_C, layout=tmp_path / "wrong.toml")
    diff_wrong = np.abs(_angle_deg(_relative(wrong.rotation, i, j)) - ref)
    assert np.median(diff_wrong) > 0.3 and np.percentile(diff_wrong, 90) > 2.0


@needs_series_c
def test_series_c_euler_convention_axes(series_c):
    """Relative-angle checks cannot tell R from Rᵀ (the 'zyx' reading of the angles is the
    inverse of 'XYZ' up to fixed frames); the axes of R_iᵀR_j can: they must map onto the
    FK ones by one fixed rotation (the tool frame)."""
    m = series_c
    i, j = _pairs(m.n, seed=1)
    v_fk = Rotation.from_matrix(_relative(_fk_rotations(m.q), i, j)).as_rotvec(degrees=True)

    def residual(R):
        v = Rotation.from_matrix(_relative(R, i, j)).as_rotvec(degrees=True)
        B, _ = Rotation.align_vectors(v, v_fk)  # v ≈ B · v_fk
        return np.median(np.linalg.norm(v - B.apply(v_fk), axis=1))

    assert residual(m.rotation) < 0.2
    ang = Rotation.from_matrix(m.rotation).as_euler("XYZ")
    assert residual(Rotation.from_euler("zyx", ang).as_matrix()) > 1.0
