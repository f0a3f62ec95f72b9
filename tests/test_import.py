"""``armcal import``: tracker exports and joint logs as a cell writes them, paired by a manifest."""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from armcal.cli.main import main
from armcal.data.importer import find_joint_columns, import_campaign, read_manifest
from armcal.data.layout import load_layout
from armcal.data.tables import read_measurements
from armcal.errors import DataError

# The header line of a Leica AT960 point export, as the issue quotes it (two spaces before a unit).
LEICA_HEADER = ("X  [mm],Y  [mm],Z  [mm],U(95)  [mm],U(95) X  [mm],U(95) Y  [mm],U(95) Z  [mm],Tilt  [deg],Q0 ,Q1 ,Q2 ,Q3 ,"
                "Image RMS  [µm],Target,Temperature  [°C],Pressure  [mBar],Humidity  [%],Time Stamp,OTG Applied,Delete")


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    q_deg = np.round(rng.uniform(-150, 150, size=(n, 6)), 3)
    P = rng.uniform(-1500, 1500, size=(n, 3)).round(4)
    R = Rotation.random(n, random_state=seed)
    return q_deg, P, R


def write_leica(path, P, R=None, start=datetime(2022, 10, 20, 16, 57, 12, 92000), temperature=23.5):
    """A Leica export: latin-1, the header above, the time stamp with its spreadsheet text mark;
    ``R`` None: a reflector campaign (no Q columns)."""
    header = LEICA_HEADER if R is not None else LEICA_HEADER.replace("Q0 ,Q1 ,Q2 ,Q3 ,", "")
    lines = [header]
    quat = None if R is None else R.as_quat()[:, [3, 0, 1, 2]]  # scipy writes x, y, z, w; Leica w first
    for i, p in enumerate(P):
        t = (start + timedelta(seconds=7 * i)).strftime("%d.%m.%Y %H:%M:%S.%f")[:-3]
        q = "" if quat is None else ",".join(f"{v:.9f}" for v in quat[i]) + ","
        lines.append(f"{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},0.{20 + i % 7},0.011,0.012,0.013,0.5,{q}0.23,TMC 30-B #5320,{temperature},1015,38,'{t},FALSE,")
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode("latin-1"))


def write_manifest(folder, parts, layout="leica", extra=""):
    text = f'layout = "{layout}"\njoint_units = "deg"\n{extra}'
    for p in parts:
        text += "\n[[part]]\n" + "".join(f'{k} = "{v}"\n' for k, v in p.items())
    path = folder / "campaign.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """Two sessions as a cell leaves them: a Leica export and an .xlsx joint log each."""
    root = tmp_path_factory.mktemp("cell")
    truth = []
    for k, name in enumerate(("station1", "station2")):
        (root / name).mkdir()
        q, P, R = _poses(12 + k, seed=k)
        write_leica(root / name / "Leica.csv", P, R)
        pd.DataFrame(q, columns=[f"j{i}" for i in range(1, 7)]).to_excel(root / name / "theta.xlsx", index=False)
        truth.append((q, P, R))
    manifest = write_manifest(root, [{"joints": f"{n}/theta.xlsx", "measurements": f"{n}/Leica.csv", "session": n, "target": "tmac_a"} for n in ("station1", "station2")])
    return root, manifest, truth


def test_leica_and_xlsx_pair_into_a_traceable_campaign(cell, tmp_path):
    root, manifest, truth = cell
    out = tmp_path / "campaign.csv"
    assert main(["import", str(manifest), "--out", str(out)]) == 0
    meas = read_measurements(out)
    q = np.concatenate([t[0] for t in truth])
    P = np.concatenate([t[1] for t in truth])
    R = np.concatenate([t[2].as_matrix() for t in truth])
    assert meas.n == 25
    np.testing.assert_array_equal(np.degrees(meas.q).round(9), q)
    np.testing.assert_allclose(meas.position, P, atol=1e-9)
    np.testing.assert_allclose(meas.rotation, R, atol=1e-8)
    assert meas.session.tolist() == ["station1"] * 12 + ["station2"] * 13
    assert set(meas.target) == {"tmac_a"}
    ex = meas.extra
    assert ex["source_file"].tolist() == ["station1/Leica.csv"] * 12 + ["station2/Leica.csv"] * 13
    assert ex["source_row"].tolist() == list(range(1, 13)) + list(range(1, 14))
    assert ex["time"].iloc[0] == "2022-10-20T16:57:12.092000" and ex["time"].iloc[1] == "2022-10-20T16:57:19.092000"
    np.testing.assert_allclose(ex["u95_mm"].to_numpy()[:3], [0.20, 0.21, 0.22])
    np.testing.assert_allclose(ex["temperature_c"].to_numpy(), 23.5)
    assert ex["probe"].iloc[0] == "TMC 30-B #5320"
    assert "Tilt  [deg]" not in ex.columns  # only the columns worth keeping


def test_reflector_export_and_german_csv_joint_log(tmp_path):
    q, P, _ = _poses(10, seed=3)
    write_leica(tmp_path / "Leica.csv", P)  # no probe: no Q columns
    lines = ["J1 [deg];J2 [deg];J3 [deg];J4 [deg];J5 [deg];J6 [deg]"] + [";".join(f"{v:.3f}".replace(".", ",") for v in row) for row in q]
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    meas = import_campaign(write_manifest(tmp_path, [{"joints": "log.csv", "measurements": "Leica.csv"}]))
    assert meas.rotation is None and meas.session.tolist() == ["default"] * 10
    np.testing.assert_allclose(np.degrees(meas.q), q, atol=1e-12)
    np.testing.assert_allclose(meas.position, P, atol=1e-9)


def test_spatial_analyzer_point_table(tmp_path):
    q, P, _ = _poses(8, seed=4)
    lines = ["Collection,Group,Point Name,X,Y,Z"] + [f"A,Robot Points,P{i + 1:04d},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}" for i, p in enumerate(P)]
    (tmp_path / "sa.csv").write_text("\n".join(lines) + "\n", encoding="cp1252")
    pd.DataFrame(np.radians(q), columns=[f"actual_q_{i}" for i in range(6)]).to_csv(tmp_path / "rtde.csv", index=False)
    man = write_manifest(tmp_path, [{"joints": "rtde.csv", "measurements": "sa.csv"}], layout="spatial-analyzer").read_text()
    (tmp_path / "campaign.toml").write_text(man.replace('joint_units = "deg"', 'joint_units = "rad"'))
    meas = import_campaign(tmp_path / "campaign.toml")
    np.testing.assert_allclose(np.degrees(meas.q), q, atol=1e-9)
    np.testing.assert_allclose(meas.position, P, atol=1e-9)
    assert meas.extra["point"].tolist()[:2] == ["P0001", "P0002"]


@pytest.mark.parametrize(
    "names, expected",
    [
        (["time", "q1", "q2", "q3", "q4", "q5", "q6"], ("q1", "q2", "q3", "q4", "q5", "q6")),
        (["A1", "A2", "A3", "A4", "A5", "A6", "A7"], ("A1", "A2", "A3", "A4", "A5", "A6", "A7")),
        (["Joint_1", "Joint_2", "Joint_3"], ("Joint_1", "Joint_2", "Joint_3")),
        (["J1 [deg]", "J2 [deg]", "J3 [deg]", "J4 [deg]", "J5 [deg]", "J6 [deg]"], ("J1 [deg]", "J2 [deg]", "J3 [deg]", "J4 [deg]", "J5 [deg]", "J6 [deg]")),
        ([f"actual_q_{i}" for i in range(6)] + ["actual_qd_0"], tuple(f"actual_q_{i}" for i in range(6))),
        (["x", "y", "speed"], None),
    ],
)
def test_joint_columns_found_by_name(names, expected):
    assert find_joint_columns(names) == expected


def test_two_joint_families_need_the_manifest_to_say(tmp_path):
    with pytest.raises(DataError, match="two sets of joint-like columns.*joint_columns"):
        find_joint_columns(["q1", "q2", "q3", "j1", "j2", "j3"])


def test_count_mismatch_names_both_counts_and_files(cell, tmp_path):
    root, _, truth = cell
    q = truth[0][0][:11]
    pd.DataFrame(q, columns=[f"q{i}" for i in range(1, 7)]).to_csv(root / "short.csv", index=False)
    man = write_manifest(root, [{"joints": "short.csv", "measurements": "station1/Leica.csv"}])
    with pytest.raises(DataError, match=r"short\.csv has 11 joint rows but station1/Leica\.csv has 12 measured points"):
        import_campaign(man)


def _cli_error(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("armcal: error:")
    return err[0]


def test_bad_manifests_are_one_line_and_write_nothing(cell, tmp_path, capsys):
    root, _, _ = cell
    out = tmp_path / "c.csv"
    cases = [
        ('layout = "leica"\n', "no [[part]] tables"),
        ('layout = "leica"\n[[part]]\njoints = "nope.xlsx"\nmeasurements = "station1/Leica.csv"\n', "joints file 'nope.xlsx' not found"),
        ('layout = "ipa-series-c"\n[[part]]\njoints = "station1/theta.xlsx"\nmeasurements = "station1/Leica.csv"\n', "describes a whole campaign"),
        ('layout = "leica"\nunits = 1\n', "unknown key"),
    ]
    for text, match in cases:
        (root / "bad.toml").write_text(text)
        assert match in _cli_error(capsys, ["import", str(root / "bad.toml"), "--out", str(out)])
        assert not out.exists()


def test_tracker_layout_alone_points_to_import(cell):
    root, _, _ = cell
    with pytest.raises(DataError, match="armcal import"):
        read_measurements(root / "station1" / "Leica.csv", layout="leica")


def test_missing_column_message_shows_the_nearest_header(tmp_path):
    (tmp_path / "lay.toml").write_text('[joints]\ncolumns = ["a1","a2","a3","a4","a5","a6"]\n[position]\ncolumns = ["X [mm]", "Y [mm]", "Z [mm]"]\n')
    (tmp_path / "d.csv").write_text("a1,a2,a3,a4,a5,a6,X[mm],Y[mm],Z[mm]\n" + "0,0,0,0,0,0,1,2,3\n")
    with pytest.raises(DataError, match=r"nearest in the file: 'X \[mm\]' → 'X\[mm\]'"):
        read_measurements(tmp_path / "d.csv", layout=tmp_path / "lay.toml")


def test_latin1_needs_a_layout_that_says_so(tmp_path):
    (tmp_path / "d.csv").write_bytes("q1,q2,q3,q4,q5,q6,x,y,z,note\n0,0,0,0,0,0,1,2,3,25 °C\n".encode("latin-1"))
    with pytest.raises(DataError, match="encoding = \"latin-1\""):
        read_measurements(tmp_path / "d.csv")
    lay = load_layout("leica")
    assert lay.encoding == "latin-1" and lay.tracker_only
    assert [name for name, _ in lay.kept_columns()] == ["u95_mm", "time", "temperature_c", "pressure_mbar", "humidity_pct", "probe"]


def test_ods_joint_log(tmp_path):
    from armcal.data.importer import read_joint_log

    q, _, _ = _poses(5, seed=5)
    pd.DataFrame(q, columns=[f"A{i}" for i in range(1, 7)]).to_excel(tmp_path / "log.ods", index=False, engine="odf")
    got, program = read_joint_log(tmp_path / "log.ods", "deg")
    np.testing.assert_allclose(np.degrees(got), q, atol=1e-12)
    assert program.empty


def test_a_programs_pose_and_cycle_columns_travel_with_the_rows(tmp_path):
    """A joint log written from `armcal iso9283 program` keeps command, pose and cycle, so the
    measured file pairs with its program row by row."""
    q, P, R = _poses(10, seed=6)
    log = pd.DataFrame(q, columns=[f"q{i}" for i in range(1, 7)])
    log.insert(0, "cycle", np.repeat([1, 2], 5))
    log.insert(0, "pose", np.tile([1, 2, 3, 4, 5], 2))
    log.insert(0, "command", "nominal")
    log.to_csv(tmp_path / "log.csv", index=False)
    write_leica(tmp_path / "Leica.csv", P, R)
    meas = import_campaign(write_manifest(tmp_path, [{"joints": "log.csv", "measurements": "Leica.csv"}]))
    assert meas.extra["pose"].tolist() == [1, 2, 3, 4, 5] * 2 and meas.extra["cycle"].tolist() == [1] * 5 + [2] * 5
    assert set(meas.extra["command"]) == {"nominal"}
