"""Closed-loop compensation of a seven-axis arm through the command line: the posture rule.

Run (minutes on a 2-core CPU, most of it calibrating the default model)::

    .venv/bin/python benchmarks/redundant_compensation.py [--robot kuka_iiwa14_r820] [--n 3640] [--targets 200] [--seed 0] [--out DIR] [--variants start,free,hold7]

What it does:

1. ``armcal simulate --protocol realistic`` (``--n`` poses) and ``armcal calibrate`` (the default
   model) on the virtual arm;
2. ``--targets`` reachable targets: the true target poses (tracker frame, noise-free) of fresh
   random joints in the middle 80 % of every joint range, with start joints those joints plus
   N(0, 1°) on every joint (a taught program's joints near the target);
3. ``armcal compensate --frame tracker`` with the start joints, without them (the posture rule
   "nearest to home"), and with ``--hold-joint 7`` (the last joint; its start value the
   generating joints', the others perturbed: a program that put it where the pose has a solution);
4. plays each served command on the virtual arm (``armcal simulate --truth … --joints …``,
   with tracker noise) and reports the closed-loop error (measured against desired) beside the
   noise floor of those measurements (measured against the truth at the commanded joints);
5. the joint motion from the start: mean and max ``|q − q_start|`` (deg, over every joint of the
   served rows) of the compensation and of the nominal numeric IK (:func:`armcal.compensate.nominal_ik`
   of the robot file's kinematics with the model's base and tool frames, from the same start);
   without start joints the distance ``‖q − home‖`` (rad) instead.

Prints one JSON object. Figures in the report of branch ``redund`` (issue 25, item 4).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def _cli(*argv) -> str:
    from armcal.cli.main import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main([str(a) for a in argv])
    if rc != 0:
        raise SystemExit(f"armcal {' '.join(map(str, argv))} failed ({rc})")
    return buf.getvalue()


def _targets(truth, n: int, seed: int):
    """Joints, start joints (rad) and true poses (tracker frame) of ``n`` reachable targets."""
    from armcal.simulate import true_pose

    robot = truth.robot
    lim = robot.limits()
    mid, half = lim.mean(axis=1), 0.4 * (lim[:, 1] - lim[:, 0])
    rng = np.random.default_rng([seed, 25])
    q = mid - half + 2 * half * rng.random((n, robot.n_joints))
    q0 = q + np.radians(rng.normal(0.0, 1.0, q.shape))
    P, R = true_pose(truth, q)
    return q, q0, P, R


def _write_targets(path: Path, P, R, q0=None) -> None:
    import torch

    from armcal.geometry.rotations import matrix_to_quat

    quat = matrix_to_quat(torch.as_tensor(R)).numpy()
    cols = {"x": P[:, 0], "y": P[:, 1], "z": P[:, 2], "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3]}
    if q0 is not None:
        cols.update({f"q{k + 1}": np.degrees(q0[:, k]) for k in range(q0.shape[1])})
    pd.DataFrame(cols).to_csv(path, index=False)


def _closed_loop(work: Path, truth_file: Path, comp: Path, P, R) -> dict:
    """Play the served rows of a compensation file on the virtual arm; errors against desired and the noise floor."""
    from armcal.data.tables import read_measurements
    from armcal.geometry.rotations import rotation_error_numpy
    from armcal.simulate import load_truth, true_pose

    df = pd.read_csv(comp)
    ok = (df["status"] == "ok").to_numpy()
    qcols = [c for c in df.columns if c.startswith("q") and c[1:].isdigit()]
    played_in = work / f"{comp.stem}.joints.csv"
    df.loc[ok, qcols].to_csv(played_in, index=False)
    played = work / f"{comp.stem}.played.csv"
    _cli("simulate", "--truth", truth_file, "--joints", played_in, "--out", played, "--seed", "9", "--force")
    truth = load_truth(truth_file)
    meas = read_measurements(played, robot=truth.robot)
    e_des = np.linalg.norm(meas.position - P[ok], axis=1)
    Pt, Rt = true_pose(truth, meas.q)
    e_floor = np.linalg.norm(meas.position - Pt, axis=1)
    e_true = np.linalg.norm(Pt - P[ok], axis=1)  # noise-free: where the arm lands against the target
    r_des = np.degrees(np.linalg.norm(rotation_error_numpy(meas.rotation, R[ok]), axis=1))
    r_floor = np.degrees(np.linalg.norm(rotation_error_numpy(meas.rotation, Rt), axis=1))
    rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
    return {"served": int(ok.sum()), "of": int(len(ok)), "refused": df.loc[~ok, "status"].value_counts().to_dict(),
            "solver_residual_max_mm": float(df.loc[ok, "solver_residual_mm"].max()),
            "closed_loop_rmse_mm": rms(e_des), "noise_floor_rmse_mm": rms(e_floor), "ratio": rms(e_des) / rms(e_floor),
            "landed_noise_free_rmse_mm": rms(e_true), "landed_noise_free_max_mm": float(e_true.max()),
            "closed_loop_rmse_deg": rms(r_des), "noise_floor_rmse_deg": rms(r_floor)}, np.radians(df[qcols].to_numpy()), ok


def _motion(q, q0, ok) -> dict:
    d = np.degrees(np.abs(q[ok] - q0[ok]))
    return {"mean_deg": float(d.mean()), "max_deg": float(d.max()), "mean_norm_rad": float(np.linalg.norm(np.radians(d), axis=1).mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="kuka_iiwa14_r820")
    ap.add_argument("--n", type=int, default=3640)
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="keep the files here (default a temporary directory)")
    ap.add_argument("--reuse", action="store_true", help="with --out: keep the campaign and model already there (to run another release on the same model)")
    ap.add_argument("--variants", default="start,free,hold7", help="which compensations to run (comma-separated; a release before --hold-joint: start,free)")
    a = ap.parse_args(argv)
    import warnings

    warnings.filterwarnings("ignore")
    from armcal.calibrator import load
    from armcal.compensate import nominal_ik
    from armcal.model.robot import load_robot
    from armcal.simulate import load_truth

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(a.out or tmp)
        work.mkdir(parents=True, exist_ok=True)
        out: dict = {"robot": a.robot, "n": a.n, "targets": a.targets, "seed": a.seed}
        t0 = time.perf_counter()
        if not (a.reuse and (work / "m" / "model.json").exists()):
            _cli("simulate", "--robot", a.robot, "--protocol", "realistic", "--n", a.n, "--seed", a.seed, "--out", work / "c.csv", "--force")
            _cli("calibrate", work / "c.csv", "--robot", a.robot, "--out", work / "m", "--force")
        out["calibrate_s"] = time.perf_counter() - t0
        truth_file = work / "c.truth.json"
        truth = load_truth(truth_file)
        q, q0, P, R = _targets(truth, a.targets, a.seed)
        _write_targets(work / "start.csv", P, R, q0)
        _write_targets(work / "free.csv", P, R)
        q0h = q0.copy()
        q0h[:, -1] = q[:, -1]  # the program put the last joint where the pose has a solution with it
        _write_targets(work / "hold.csv", P, R, q0h)
        cal = load(work / "m")
        for name, extra in (("start", ()), ("free", ()), ("hold7", ("--hold-joint", "7"))):
            if name not in a.variants.split(","):
                continue
            src = work / {"start": "start.csv", "free": "free.csv", "hold7": "hold.csv"}[name]
            comp = work / f"comp_{name}.csv"
            t = time.perf_counter()
            printed = _cli("compensate", work / "m", src, "--frame", "tracker", "--out", comp, "--no-r95", "--force", *extra)
            rep, qc, ok = _closed_loop(work, truth_file, comp, P, R)
            rep["seconds"] = time.perf_counter() - t
            rep["summary"] = printed.strip().splitlines()
            if name == "free":
                home = np.zeros(q.shape[1]) if cal.geometric_.robot.home is None else cal.geometric_.robot.home_joints()
                rep["dist_to_home_rad"] = {"mean": float(np.linalg.norm(qc[ok] - home, axis=1).mean()), "max": float(np.linalg.norm(qc[ok] - home, axis=1).max())}
                rep["max_from_generating_joints_deg"] = float(np.degrees(np.abs(qc[ok] - q[ok])).max())
            else:
                rep["motion_from_start"] = _motion(qc, q0 if name == "start" else q0h, ok)
            if name == "hold7":
                rep["held_joint_max_change_deg"] = float(np.abs(np.degrees(qc[ok, -1]) - np.degrees(q0h[ok, -1])).max())
            out[name] = rep
        # the nominal numeric IK from the same start: the robot file's kinematics in the model's base and tool frames
        geo = cal.geometric_
        nominal = load_robot(a.robot)
        P_b, R_b = geo.to_base(P, R, geo.resolve_sessions(np.full(len(P), next(iter(geo.bases)), dtype=object), len(P)))
        T = np.zeros((len(P), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R_b, P_b, 1.0
        tool = geo.tool_matrices_numpy(np.full(len(P), next(iter(geo.tools)), dtype=object), len(P))
        ik = nominal_ik(nominal, T, q0, tool=tool)
        out["nominal_ik_from_start"] = {"ok": int(ik.ok.sum()), **_motion(ik.q, q0, ik.ok)}
        out["total_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
