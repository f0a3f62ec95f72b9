"""Tracker stations and probe mounts pooled under one label: found, named, labelled, never
silently fitted."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from armcal import Calibrator
from armcal.cli.main import main
from armcal.data.tables import read_measurements, write_measurements
from armcal.errors import PooledGroupsError, PoorFitError
from armcal.geometry.rotations import pose_from_xyz_rpy
from armcal.identification.consistency import check_consistency
from armcal.identification.groups import describe_findings, find_groups, group_labels
from armcal.model.robot import load_robot
from armcal.simulate import play, simulate

from test_import import write_leica, write_manifest

ROBOT = load_robot("staubli_tx2_90l")
CUT_STATION, CUT_MOUNT = 150, 220  # 0-based first rows of the second station / mount


@pytest.fixture(scope="module")
def sim():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(ROBOT, "realistic", 360, seed=11)


@pytest.fixture(scope="module")
def stations(sim):
    """Rows from CUT_STATION on measured from a second station 88 mm and 1° away."""
    meas, _ = sim
    X = pose_from_xyz_rpy(np.array([60.0, -60.0, 25.0]), np.radians([0.6, -0.5, 0.6])).numpy()
    P, R = meas.position.copy(), meas.rotation.copy()
    P[CUT_STATION:] = P[CUT_STATION:] @ X[:3, :3].T + X[:3, 3]
    R[CUT_STATION:] = X[:3, :3] @ R[CUT_STATION:]
    return replace(meas, position=P, rotation=R, source="stations.csv", meta=dict(meas.meta))


@pytest.fixture(scope="module")
def mounts(sim):
    """Rows from CUT_MOUNT on measured with the probe remounted 180° about the flange axis."""
    meas, truth = sim
    key = truth.targets[0]
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    other = play(replace(truth, tools={key: flip @ truth.tools[key]}), meas.q[CUT_MOUNT:], session=truth.sessions[0], target=key, seed=3)
    return replace(meas, position=np.r_[meas.position[:CUT_MOUNT], other.position], rotation=np.r_[meas.rotation[:CUT_MOUNT], other.rotation],
                   source="mounts.csv", meta=dict(meas.meta))


def test_two_stations_are_found_to_the_row(stations):
    (f,) = find_groups(stations, ROBOT)
    assert f.kind == "station" and f.file_rows == ((1, CUT_STATION), (CUT_STATION + 1, 360))
    mm, deg = f.offsets[0]
    assert mm == pytest.approx(88.5, abs=1.0) and deg == pytest.approx(0.99, abs=0.05)
    assert f.rms_split_mm < 0.5 < 10 < f.rms_pooled_mm
    assert describe_findings([f]).startswith(f"rows 1–{CUT_STATION} and {CUT_STATION + 1}–360 look like two tracker stations, 88.")
    session, target = group_labels(stations, [f])
    assert session[0] == "default-1" and session[-1] == "default-2" and set(target) == {"default"}


def test_two_mounts_are_found_and_told_from_stations(mounts):
    (f,) = find_groups(mounts, ROBOT)
    assert f.kind == "mount" and f.file_rows == ((1, CUT_MOUNT), (CUT_MOUNT + 1, 360))
    assert f.offsets[0][1] == pytest.approx(180.0, abs=0.1)


def test_one_station_and_scattered_bad_readings_are_no_groups(sim):
    meas, _ = sim
    bad = meas.position.copy()
    bad[[17, 90, 200, 301]] += 3.0  # four lost-lock readings
    assert find_groups(replace(meas, position=bad, meta=dict(meas.meta)), ROBOT) == []


def test_calibrate_refuses_pooled_stations_naming_the_rows(stations):
    with pytest.raises(PoorFitError, match=rf"rows 1–{CUT_STATION} and {CUT_STATION + 1}–360 look like two tracker stations.*--detect-sessions"):
        Calibrator(ROBOT, method="lm").fit(stations)
    labelled = replace(stations, session=np.where(np.arange(360) < CUT_STATION, "a", "b").astype(object), meta=dict(stations.meta))
    cal = Calibrator(ROBOT, method="lm").fit(labelled)
    assert cal.identification_.rms_position_mm < 0.5 and len(cal.rejected_rows_) <= 0.05 * 360


def test_a_mount_mix_is_not_blamed_on_a_convention(mounts):
    with pytest.raises(PooledGroupsError, match="look like tracker stations or probe mounts pooled.*not a unit or convention mix-up"):
        check_consistency(mounts, ROBOT)


def test_more_than_five_percent_outliers_are_refused(sim):
    meas, _ = sim
    bad = meas.position.copy()
    rows = np.arange(0, 360, 12)  # 30 scattered bad readings, 8 %
    bad[rows] += np.array([40.0, -30.0, 20.0])
    with pytest.raises(PoorFitError, match=r"rejects 30 of 360 rows \(8\.3 %, more than 5 %\) as outliers: rows 1, 13, 25"):
        Calibrator(ROBOT, method="lm").fit(replace(meas, position=bad, meta=dict(meas.meta)))
    cal = Calibrator(ROBOT, method="lm", identification={"accept_poor_fit": True}).fit(replace(meas, position=bad, meta=dict(meas.meta)))
    assert len(cal.rejected_rows_) == 30


def test_import_detect_sessions_labels_the_campaign(stations, tmp_path, capsys):
    q = np.degrees(stations.q)
    pd.DataFrame(q, columns=[f"q{i}" for i in range(1, 7)]).to_csv(tmp_path / "theta.csv", index=False)
    from scipy.spatial.transform import Rotation

    write_leica(tmp_path / "Leica.csv", stations.position, Rotation.from_matrix(stations.rotation))
    man = write_manifest(tmp_path, [{"joints": "theta.csv", "measurements": "Leica.csv"}])
    out = tmp_path / "campaign.csv"
    assert main(["import", str(man), "--out", str(out), "--detect-sessions", "--robot", "staubli_tx2_90l"]) == 0
    said = capsys.readouterr().out
    assert f"found and labelled: rows 1–{CUT_STATION} and {CUT_STATION + 1}–360 look like two tracker stations" in said
    meas = read_measurements(out)
    assert meas.sessions == ["default-1", "default-2"] and (meas.session == "default-1").sum() == CUT_STATION
    assert main(["import", str(man), "--out", str(tmp_path / "c2.csv"), "--detect-sessions"]) == 2
    assert "name it with --robot" in capsys.readouterr().err
