"""Which residual model should armcal's default use? GP residual candidates on real UR10 data.

    .venv/bin/python benchmarks/residual_models.py                       # default candidates, seed 0
    .venv/bin/python benchmarks/residual_models.py --seeds 0 1 2 --only lm gp_lm sgp_lm
    .venv/bin/python benchmarks/residual_models.py --campaigns            # 50 / 100 / 200 training poses
    .venv/bin/python benchmarks/residual_models.py --sim                  # realistic simulation check
    .venv/bin/python benchmarks/residual_models.py --out-of-region        # train q1 < 0, test q1 > 0

Series C (IPA, UR10, random poses), a random 70/30 split per seed (1,941 / 832 poses). Every
candidate is fitted on the 70 % and scored on the 30 %: position error (mm) mean / RMSE / max,
orientation (deg) likewise, the share of held-out poses inside the model's 95 % radius
(``cov``), and the fit time (s) on this machine. Candidates (``--only``):

* ``lm`` — ``Calibrator("ur10", method="lm")``: the skeleton alone.
* ``hybrid`` — ``Calibrator("ur10")``: today's default (LM + residual networks).
* ``gp_lm`` — the issue's baseline: exact GP (scikit-learn) on the LM residuals.
* ``sgp_lm`` — the same with the sparse path (SGPR, ``N_INDUCING`` inducing points).
* ``gp_lmje`` / ``sgp_lmje`` — GP on the LM + joint-errors (``"all"``) skeleton.
* ``sgp_hybrid`` — sparse GP on the residual the hybrid leaves.
* ``sgp_lm_enc`` — sparse GP on the paper's 90-feature encoding.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

from armcal.calibrator import Calibrator
from armcal.data.tables import read_measurements
from armcal.geometry.rotations import rotation_error, so3_exp, so3_log
from armcal.learning.gp import ResidualGP

SERIES_C = "/work/shared/data/ipa-robot-accuracy/Series_C/measurements_random_poses.csv"
CANDIDATES = ("lm", "hybrid", "gp_lm", "sgp_lm", "gp_lmje", "sgp_lmje", "sgp_hybrid", "sgp_lm_enc")
DEFAULT = ("lm", "sgp_lm", "sgp_lmje")


def base_residuals(predict_base, geo, meas) -> tuple[np.ndarray, np.ndarray | None]:
    """Measured minus predicted pose in the robot base frame: dP (N, 3) mm, dpsi (N, 3) rad."""
    P, R = geo.to_base(meas.position, meas.rotation, meas.session)
    Pt, Rt = predict_base(meas.q, meas.target)
    dpsi = None if R is None else rotation_error(torch.as_tensor(R), torch.as_tensor(Rt)).numpy()
    return P - Pt, dpsi


def _skeleton_predict(cal):
    def f(q, target):
        with torch.inference_mode():
            T = cal.geometric_.base_target(q, target).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    return f


def _row(name, eP, eR, rP, rR, seconds) -> dict:
    row = {"model": name, "pos_mean": eP.mean(), "pos_rmse": np.sqrt((eP**2).mean()), "pos_max": eP.max(), "rot_mean": eR.mean(), "rot_rmse": np.sqrt((eR**2).mean()), "rot_max": eR.max(), "fit_s": seconds}
    row["pos_cov"] = np.nan if rP is None else float((eP <= rP).mean())
    row["rot_cov"] = np.nan if rR is None else float((eR <= rR).mean())
    row["pos_r95_med"] = np.nan if rP is None else float(np.median(rP))
    return row


def evaluate(name: str, train, test, seed: int) -> dict:
    """Fit candidate ``name`` on ``train`` and score it on ``test`` (base frame, mm / deg)."""
    t0 = time.perf_counter()
    skeleton = {"method": "lm"} | ({"identification": {"joint_errors": "all"}} if "lmje" in name else {})
    if name in ("hybrid", "sgp_hybrid"):
        cal = Calibrator("ur10", seed=seed).fit(train)
        predict = cal.predict_base
    else:
        cal = Calibrator("ur10", seed=seed, **skeleton).fit(train)
        predict = _skeleton_predict(cal)
    gp = None
    if name.startswith(("gp_", "sgp_")):
        dP, dpsi = base_residuals(predict, cal.geometric_, train)
        opts = {"sparse_above": 10**9} if name.startswith("gp_") else {"sparse_above": 0}
        gp = ResidualGP(features="encoded" if name.endswith("_enc") else "sincos", seed=seed, **opts).fit(train.q, dP, dpsi)
    seconds = time.perf_counter() - t0
    dP, dpsi = base_residuals(predict, cal.geometric_, test)
    rP = rR = None
    if gp is not None:
        mP, mpsi = gp.predict(test.q)
        dP = dP - mP
        E = so3_exp(torch.as_tensor(dpsi)) @ so3_exp(torch.as_tensor(-mpsi))  # R_meas·(Exp(mpsi)·R_t)ᵀ
        dpsi = so3_log(E).numpy()
        rP, rR = gp.radius95(test.q)
    return _row(name, np.linalg.norm(dP, axis=1), np.degrees(np.linalg.norm(dpsi, axis=1)), rP, rR, seconds)


def print_table(rows: list[dict], title: str):
    print(f"\n{title}")
    cols = ("pos_mean", "pos_rmse", "pos_max", "pos_cov", "pos_r95_med", "rot_mean", "rot_rmse", "rot_max", "rot_cov", "fit_s")
    print(f"{'model':<12}" + "".join(f"{c:>18}" for c in cols))
    for name in dict.fromkeys(r["model"] for r in rows):
        rs = [r for r in rows if r["model"] == name]
        cells = []
        for c in cols:
            v = np.array([r[c] for r in rs], dtype=float)
            cells.append(f"{v.mean():>10.4f} ± {v.std():<5.3f}" if len(v) > 1 else f"{v.mean():>18.4f}")
        print(f"{name:<12}" + "".join(cells))
    sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=CANDIDATES, default=list(DEFAULT))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--data", default=SERIES_C)
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    meas = read_measurements(args.data, layout="ipa-series-c")
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    rows = []
    for seed in args.seeds:
        train, test = meas.split((0.7, 0.3), seed=seed)
        for name in args.only:
            rows.append(evaluate(name, train, test, seed))
            print(f"seed {seed} {name}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[-1].items() if k != "model"), flush=True)
    print_table(rows, f"Series C random 70/30, seeds {args.seeds} (mm / deg; cov = share inside the 95 % radius)")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
