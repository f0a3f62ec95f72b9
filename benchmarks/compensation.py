"""Closed-loop compensation benchmark on the virtual Staubli TX2-90L.

Run (about 5–15 minutes on a 2-core CPU, most of it training the hybrid model)::

    .venv/bin/python benchmarks/compensation.py [--n 3640] [--targets 1000] [--methods hybrid lm] [--seed 0] [--threads 1]

``--quick`` (a few seconds) is a smoke run: 800 poses, 200 targets, throughput on 2,000, lm only.

What it does, for each calibration method:

1. simulates the realistic protocol (3,640 poses, seed ``--seed``), holds out 15 % for test and
   calibrates on the rest;
2. the model's own forward error on the held-out poses: against the measurements (noisy) and
   against the noise-free truth;
3. makes ``--targets`` desired poses the real arm can reach: the true target poses of fresh random
   joints (tracker frame, noise-free);
4. compensates them (no start joints: geometric IK of the model's skeleton, then LM on the full
   model), plays the compensated joints on the simulated arm (noise-free and with tracker noise)
   and reports the achieved pose error against the desired pose;
5. the same for the joints the *nominal* model gives (nominal DH IK with the model's base and tool
   frames — what an uncalibrated controller with registered frames would command);
6. throughput on 10,000 targets (with start joints, and with the geometric IK) and the latency of
   one target.

7. **served**: ``--served`` targets (default 1,000) from joints in the middle 80 % of every joint
   range (margin 0.8) and away from singularities (σ_min/σ_max of the 6×6 Jacobian, orientation
   rows × 1 m, at least 2e-2), compensated without start joints in the configuration of the
   joints they came from; the compensated joints are played on the virtual arm's truth
   (:func:`armcal.simulate.play`, noise-free) and where they land is compared with the target.
   Every such target must be served (no refusal); figures: served, mean and max landed error.
   ``--served-full N`` adds the same for N targets from joints anywhere inside the limits (no
   margin, no singularity filter), the configuration left free.

Target: achieved error (noise-free) within 1.2× the model's noise-free forward error.

Measured 2026-12-16 (shared 2-core CPU, load 2.6; closed-form IK seeding): served 1000 of 1000
for hybrid (landed mean 0.0018 mm, max 0.0042 mm) and lm (landed mean 0.142 mm, max 0.360 mm);
lm achieved / forward RMSE 0.977; 10,000 targets: 6,870/s with start joints, 3,165/s with the
geometric IK (the numerical seed search before: ~500/s).
Measured again 2026-12-16 after the NumPy fast paths of the compensation (load ~2.2,
``--served-only``): served 1000 of 1000 for hybrid (landed mean 0.0018 mm, max 0.0042 mm) and lm
(landed mean 0.142 mm, max 0.360 mm), the same landed figures as before.
Again after the second round of per-call cuts (load ~0.8, ``--served-only``): 1000 of 1000 for
both, landed mean / max 0.0018 / 0.0042 mm (hybrid) and 0.142 / 0.360 mm (lm), as before.
And with armcal calibrate's model (``--served-only --methods default``: the hybrid with its residual
GP stack, load ~0.9, 55 s to fit): 1000 of 1000 served, configuration kept, landed mean / max
0.0018 / 0.0042 mm (on this simulation the stack keeps the skeleton's pose, which is at the noise
floor, and adds its radii), 1.05 s for the 1,000 targets with their pos_r95_mm.
After the joint-error model's NumPy twin and the edge rows' nearest-first polish (the same day,
``--served-only --methods default lm``; the default model kept its joint errors ``all``): 1000 of
1000 served for both, configuration kept, landed mean / max 0.0018 / 0.0042 mm (default) and
0.142 / 0.360 mm (lm), as before; the default model's 1,000 targets with their pos_r95_mm in 0.72 s.
With the fallbacks for targets next to a singularity (the same day, ``--served-only --methods
default lm --served-full 10000``): the served check as before (1000 of 1000 for both, landed mean /
max 0.0018 / 0.0042 mm and 0.142 / 0.360 mm); over the whole joint range the default model served
9,999 of 10,000 (the code before: 9,998; the one left has the elbow exactly stretched, q3 = −0.0°,
and stops at 0.00068 mm, tolerance 0.0001 mm), landed mean / max 0.0017 / 0.0045 mm; lm served
9,988 before and after: its 12 refusals are poses of the true arm with the elbow stretched that the
lm model, the skeleton alone, does not reach (its nearest approach 0.03–0.06 mm away): out of the
calibrated model's reach, and refused as such.
All figures: position mm, orientation deg; the machine's load average is printed beside the timings.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from armcal.calibrator import Calibrator  # noqa: E402
from armcal.compensate import compensate_poses, nominal_ik  # noqa: E402
from armcal.geometry.ik import skeleton_jacobian  # noqa: E402
from armcal.model.configuration import configuration_family, configuration_flags, configuration_names  # noqa: E402
from armcal.data.targets import Targets  # noqa: E402
from armcal.model.robot import load_robot  # noqa: E402
from armcal.geometry.rotations import so3_log  # noqa: E402
from armcal.simulate import play, sample_joints, simulate, true_pose  # noqa: E402


def _errors(P_ref, R_ref, P, R) -> dict:
    dp = np.linalg.norm(P - P_ref, axis=1)
    da = np.degrees(np.linalg.norm(so3_log(torch.as_tensor(R_ref @ np.swapaxes(R, 1, 2))).numpy(), axis=1))

    def stats(x):
        return {"mean": float(x.mean()), "rmse": float(np.sqrt((x * x).mean())), "p95": float(np.percentile(x, 95)), "max": float(x.max())}

    return {"n": int(len(dp)), "position_mm": stats(dp), "orientation_deg": stats(da)}


def _line(label: str, rep: dict) -> str:
    p, o = rep["position_mm"], rep["orientation_deg"]
    return (
        f"  {label:<44} n={rep['n']:<5} pos mean {p['mean']:.4f} rmse {p['rmse']:.4f} p95 {p['p95']:.4f} max {p['max']:.4f}"
        f" | ori mean {o['mean']:.4f} rmse {o['rmse']:.4f} max {o['max']:.4f}"
    )


def _throughput(cal, truth, robot, n: int, seed: int, with_start: bool) -> tuple[float, dict]:
    q = sample_joints(robot, n, np.random.default_rng([seed, 99]))
    P, R = true_pose(truth, q)
    tg = Targets(position=P, rotation=R, q=q if with_start else None)
    t0 = time.perf_counter()
    res = compensate_poses(cal, tg)
    dt = time.perf_counter() - t0
    return n / dt, res.summary()


def _latency(cal, truth, robot, seed: int, repeats: int = 20) -> float:
    q = sample_joints(robot, repeats, np.random.default_rng([seed, 98]))
    P, R = true_pose(truth, q)
    times = []
    for i in range(repeats):
        tg = Targets(position=P[i : i + 1], rotation=R[i : i + 1], q=q[i : i + 1])
        t0 = time.perf_counter()
        compensate_poses(cal, tg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def served_joints(robot, n: int, rng: np.random.Generator, margin: float = 0.8, ratio: float = 2e-2) -> np.ndarray:
    """(n, 6) joints (rad) in the middle ``margin`` of every joint range (limits ∩ ±180°) whose
    6×6 Jacobian (orientation rows × 1000 mm) has σ_min/σ_max ≥ ``ratio``."""
    lim = robot.limits()
    lo, hi = np.maximum(lim[:, 0], -np.pi), np.minimum(lim[:, 1], np.pi)
    mid, half = (lo + hi) / 2, margin * (hi - lo) / 2
    out = []
    while sum(len(x) for x in out) < n:
        q = mid - half + 2 * half * rng.random((4 * n, 6))
        _, J = skeleton_jacobian(torch.as_tensor(q), robot.dh_table(), robot.convention)
        J[:, 3:] *= 1000.0
        sv = torch.linalg.svdvals(J).numpy()
        out.append(q[sv[:, -1] >= ratio * sv[:, 0]])
    return np.concatenate(out)[:n]


def served(cal, robot, truth, n: int, seed: int) -> dict:
    """Closed loop: targets reachable inside the joint limits, compensated in the configuration of
    the joints they came from, played on the truth; every one must be served."""
    q_t = served_joints(robot, n, np.random.default_rng([seed, 55]))
    P_d, R_d = true_pose(truth, q_t)
    family = configuration_family(robot)
    config = configuration_names(configuration_flags(q_t, robot, family), family)
    res = compensate_poses(cal, Targets(position=P_d, rotation=R_d), frame="tracker", configuration=config)
    ok = res.ok
    landed = play(truth, res.q[ok], noise=False)
    err = _errors(P_d[ok], R_d[ok], landed.position, landed.rotation)
    kept = bool(np.all(res.configuration[ok] == config[ok]))
    print(f"  served {int(ok.sum())} of {n} reachable targets (configuration kept: {kept}); {res.summary_line()}")
    for st in sorted(set(res.status) - {"ok"}):
        i = int(np.flatnonzero(res.status == st)[0])
        print(f"    e.g. {st}: {res.reason[i]}  (q_t = {np.round(np.degrees(q_t[i]), 1).tolist()} deg)")
    print(_line("served targets, landed (truth, noise-free)", err))
    return {"n": n, "served": int(ok.sum()), "refused": res.summary()["refused"], "configuration_kept": kept, "landed": err, "seconds": res.seconds}


def served_full(cal, robot, truth, n: int, seed: int) -> dict:
    """The same closed loop for targets from joints anywhere inside the limits
    (:func:`armcal.simulate.sample_joints`: no margin, no singularity filter — stretched elbows,
    the wrist centre on the shoulder's cylinder, wrist flips included), compensated with the
    configuration left free (next to a singularity the configuration the joints came from is
    float noise). A refusal of such a target is armcal's failure: the arm reaches every one."""
    q_t = sample_joints(robot, n, np.random.default_rng([seed, 56]))
    P_d, R_d = true_pose(truth, q_t)
    res = compensate_poses(cal, Targets(position=P_d, rotation=R_d), frame="tracker")
    ok = res.ok
    landed = play(truth, res.q[ok], noise=False)
    err = _errors(P_d[ok], R_d[ok], landed.position, landed.rotation)
    print(f"  whole joint range: served {int(ok.sum())} of {n}; {res.summary_line()}")
    for i in np.flatnonzero(~ok)[:5]:
        print(f"    {res.status[i]}: {res.reason[i]}  (q_t = {np.round(np.degrees(q_t[i]), 1).tolist()} deg)")
    print(_line("whole-range targets, landed (truth, noise-free)", err))
    return {"n": n, "served": int(ok.sum()), "refused": res.summary()["refused"], "landed": err, "seconds": res.seconds}


def run(method: str, args, robot, meas, truth, test) -> dict:
    print(f"\n== {method} ==", flush=True)
    t0 = time.perf_counter()
    ident = None if args.joint_errors is None else {"joint_errors": args.joint_errors}
    kw = {"method": "hybrid", "residual_gp": True} if method == "default" else {"method": method}  # default: what armcal calibrate fits
    cal = Calibrator(robot, seed=args.seed, identification=ident, **kw).fit(meas)
    print(f"  calibrated on {meas.n} poses in {time.perf_counter() - t0:.1f} s; kept {cal.kept_}; joint errors {getattr(cal, 'joint_error_choice_', None)}", flush=True)
    out = {"method": method, "fit_seconds": cal.fit_seconds_}
    out["served"] = served(cal, robot, truth, args.served, args.seed)
    if args.served_full:
        out["served_full"] = served_full(cal, robot, truth, args.served_full, args.seed)
    if args.served_only:
        return out

    # (a) the model's own forward error on held-out poses
    P_pred, R_pred = cal.predict(test.q, test.session, test.target)
    P_true, R_true = true_pose(truth, test.q, test.session, test.target)
    out["forward_vs_measured"] = _errors(test.position, test.rotation, P_pred, R_pred)
    out["forward_vs_truth"] = _errors(P_true, R_true, P_pred, R_pred)
    print(_line("model forward error, held out vs measured", out["forward_vs_measured"]))
    print(_line("model forward error, held out vs truth", out["forward_vs_truth"]))

    # desired poses the real arm can reach
    q_t = sample_joints(robot, args.targets, np.random.default_rng([args.seed, 77]))
    P_d, R_d = true_pose(truth, q_t)
    t1 = time.perf_counter()
    res = compensate_poses(cal, Targets(position=P_d, rotation=R_d))
    out["compensation"] = res.summary()
    out["compensation"]["seconds_with_ik"] = time.perf_counter() - t1
    print(f"  {res.summary_line()}")
    for s in sorted(set(res.status) - {"ok"}):
        i = int(np.flatnonzero(res.status == s)[0])
        print(f"    e.g. {s}: {res.reason[i]}")
    ok = res.ok
    P_a, R_a = true_pose(truth, res.q[ok])
    out["achieved_noise_free"] = _errors(P_d[ok], R_d[ok], P_a, R_a)
    m = play(truth, res.q[ok], seed=args.seed + 1000, noise=True)
    out["achieved_measured"] = _errors(P_d[ok], R_d[ok], m.position, m.rotation)
    print(_line("compensated joints played, noise-free", out["achieved_noise_free"]))
    print(_line("compensated joints played, measured (noisy)", out["achieved_measured"]))

    # (b) nominal IK with the model's frames
    geo = cal.geometric_
    B = geo.bases[next(iter(geo.bases))]
    Binv = np.linalg.inv(B)
    T_d = np.tile(np.eye(4), (len(P_d), 1, 1))
    T_d[:, :3, 3], T_d[:, :3, :3] = P_d, R_d
    ik = nominal_ik(robot, Binv @ T_d, tool=geo.tools[next(iter(geo.tools))])
    P_n, R_n = true_pose(truth, ik.q[ik.ok])
    out["nominal_ik"] = _errors(P_d[ik.ok], R_d[ik.ok], P_n, R_n)
    print(_line(f"nominal-IK joints played, noise-free ({int(ik.ok.sum())} solved)", out["nominal_ik"]))

    ratio = out["achieved_noise_free"]["position_mm"]["rmse"] / out["forward_vs_truth"]["position_mm"]["rmse"]
    out["ratio_achieved_to_forward_rmse"] = ratio
    print(f"  achieved / forward position RMSE (noise-free): {ratio:.3f} (target <= 1.2)")

    # speed
    rate_q, s_q = _throughput(cal, truth, robot, args.speed_n, args.seed, with_start=True)
    rate_ik, s_ik = _throughput(cal, truth, robot, args.speed_n, args.seed, with_start=False)
    lat = _latency(cal, truth, robot, args.seed)
    out["speed"] = {"targets_per_s_with_start": rate_q, "targets_per_s_with_ik": rate_ik, "single_target_latency_s": lat, "n": args.speed_n,
                    "ok_with_start": s_q["ok"], "ok_with_ik": s_ik["ok"]}
    print(f"  speed on {args.speed_n} targets: {rate_q:,.0f} targets/s with start joints ({s_q['ok']} met), {rate_ik:,.0f} targets/s with the geometric IK ({s_ik['ok']} met); one target: {lat * 1e3:.1f} ms (median of 20)")
    print(f"  load average now: {os.getloadavg()[0]:.2f} (2-core machine), torch threads {torch.get_num_threads()}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3640, help="simulated poses")
    ap.add_argument("--targets", type=int, default=1000, help="desired poses to compensate")
    ap.add_argument("--speed-n", type=int, default=10000, help="targets of the throughput figure")
    ap.add_argument("--methods", nargs="+", default=["hybrid", "lm"], help="calibration methods; 'default' is armcal calibrate's model (the hybrid with its residual GP stack)")
    ap.add_argument("--joint-errors", default=None, help="identification joint_errors option (default: the calibrator's)")
    ap.add_argument("--served", type=int, default=1000, help="reachable targets of the closed-loop 'served' check")
    ap.add_argument("--served-only", action="store_true", help="calibrate, run the 'served' check, and stop")
    ap.add_argument("--served-full", type=int, default=0, help="targets of the same check over the whole joint range, configuration free (default 0: skipped)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core CPU)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--quick", action="store_true", help="smoke run: --n 800 --targets 200 --speed-n 2000 --methods lm")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.targets, args.speed_n, args.methods = 800, 200, 2000, ["lm"]
    torch.set_num_threads(args.threads)
    robot = load_robot("staubli_tx2_90l")
    data, truth = simulate(robot, "realistic", args.n, seed=args.seed)
    meas, test = data.split((0.85, 0.15), seed=args.seed)
    print(f"Staubli TX2-90L, realistic simulation: {data.n} poses (seed {args.seed}), {meas.n} to calibrate, {test.n} held out; {args.targets} targets")
    results = [run(m, args, robot, meas, truth, test) for m in args.methods]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
