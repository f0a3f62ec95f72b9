"""Reference outputs of calibration and compensation, saved once and compared array for array.

    .venv/bin/python benchmarks/reference_outputs.py save DIR      # before a refactor
    .venv/bin/python benchmarks/reference_outputs.py compare DIR   # after each step: exit 1 on any difference

A refactor that moves code must change no number. This script fits every method on a small
realistic TX2-90L simulation (and the default model, the stack and its radii included, on a
position-only one and on a campaign too small for networks), saves each model directory and
records ``model.json`` (less its date, times and the data file's path), the saved arrays, the
predictions and radii on fresh joints; then it compensates 10,000 virtual-arm targets without
start joints, targets with start joints, position-only targets, joint programs, a UR10 and a
KUKA-like arm next to a singularity, and records joints, statuses, reasons, iterations and
residuals. ``compare`` recomputes everything and checks it with ``np.array_equal`` (NaN equal to
NaN). It takes a few minutes on the shared 2-core machine; the fits are seeded, so two runs of
the same code agree bit for bit.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1] / "tests"))

_SMALL = {"max_epochs": 3, "hidden_pos": [32, 16], "hidden_rot": [32, 16], "batch_size": 64}
_VOLATILE = {"date_utc", "fit_seconds", "seconds", "data_file", "time_s", "elapsed_s"}


def _scrub(x):
    """model.json without what changes from run to run (dates, times)."""
    if isinstance(x, dict):
        return {k: _scrub(v) for k, v in x.items() if k not in _VOLATILE}
    if isinstance(x, list):
        return [_scrub(v) for v in x]
    return x


def _models():
    from armcal.calibrator import Calibrator
    from armcal.simulate import simulate

    robot = "staubli_tx2_90l"
    meas, _ = simulate(robot, "realistic", 500, seed=3)
    pos, _ = simulate(robot, "realistic", 400, seed=5, orientation=False)
    small, _ = simulate(robot, "realistic", 60, seed=6)
    two, _ = simulate(robot, "realistic", 300, seed=7, n_sessions=2, n_targets=2)
    none = {"joint_errors": "none"}
    specs = {
        "nominal": (meas, dict(method="nominal")),
        "frames": (meas, dict(method="frames")),
        "lm": (meas, dict(method="lm", identification=none)),
        "lm_auto": (small, dict(method="lm", identification={"joint_errors": "auto"})),
        "hybrid": (meas, dict(method="hybrid", params=_SMALL, identification=none, keep_better=False)),
        "hybrid_auto_kept": (meas, dict(method="hybrid", params=_SMALL)),
        "coupled": (meas, dict(method="coupled", params=_SMALL, identification=none, keep_better=False)),
        "dnn": (meas, dict(method="dnn", params=_SMALL)),
        "gp": (meas, dict(method="gp", identification=none)),
        "default": (meas, dict(method="hybrid", params=_SMALL, keep_better=False, residual_gp=True, uncertainty=True)),
        "default_kept": (meas, dict(method="hybrid", params=_SMALL, residual_gp=True, uncertainty=True)),
        "default_posonly": (pos, dict(method="hybrid", params=_SMALL, keep_better=False, residual_gp=True, uncertainty=True)),
        "hybrid_uncertainty": (meas, dict(method="hybrid", params=_SMALL, identification=none, keep_better=False, uncertainty=True)),
        "lm_uncertainty": (meas, dict(method="lm", identification=none, uncertainty=True)),
        "small_default": (small, dict(method="hybrid", params=_SMALL, residual_gp=True, uncertainty=True)),
        "two_sessions": (two, dict(method="hybrid", params=_SMALL, identification=none, keep_better=False, residual_gp=True, uncertainty=True)),
    }
    for name, (data, kw) in specs.items():
        yield name, data, Calibrator(robot, **kw).fit(data)


def _record(out: dict, key: str, value) -> None:
    if value is None:
        out[key] = np.array("<None>")
        return
    a = np.asarray(value)
    out[key] = a.astype(str) if a.dtype == object else a


def _calibration(out: dict, work: Path) -> dict:
    from armcal.calibrator import load
    from armcal.simulate import sample_joints

    cals = {}
    for name, data, cal in _models():
        d = cal.save(work / name)
        meta = json.loads((d / "model.json").read_text())
        out[f"{name}/model.json"] = np.array(json.dumps(_scrub(meta), sort_keys=True))
        for f in sorted(d.glob("*.npz")):
            with np.load(f) as z:
                for k in z.files:
                    out[f"{name}/{f.name}/{k}"] = z[k]
        for f in sorted(d.glob("*.toml")):
            out[f"{name}/{f.name}"] = np.array(f.read_text())
        q = sample_joints(cal.geometric_.robot, 300, np.random.default_rng(11))
        for which, c in (("fit", cal), ("load", load(d))):
            P, R = c.predict(q)
            _record(out, f"{name}/{which}/predict_P", P)
            _record(out, f"{name}/{which}/predict_R", R)
            P1, R1 = c.predict_base(q[:3])
            _record(out, f"{name}/{which}/predict_base_few", np.concatenate([P1.ravel(), R1.ravel()]))
            if c.has_uncertainty:
                u = c.pose_uncertainty(q)
                _record(out, f"{name}/{which}/r95_pos", u["pos_r95_mm"])
                _record(out, f"{name}/{which}/r95_rot", u["rot_r95_deg"])
            sc = c.score(data)
            out[f"{name}/{which}/score"] = np.array(json.dumps(sc, sort_keys=True, default=str))
        cals[name] = cal
    return cals


def _result(out: dict, key: str, res) -> None:
    for f in ("q", "q_start", "status", "reason", "residual_mm", "residual_deg", "iterations", "desired_base", "configuration", "orientation_source", "pos_r95_mm", "session", "target"):
        _record(out, f"{key}/{f}", getattr(res, f))
    info = {k: v for k, v in res.info.items()}
    out[f"{key}/info"] = np.array(json.dumps(info, sort_keys=True, default=str))


def _compensation(out: dict, cals: dict) -> None:
    from helpers import KR6_LIKE_TOML

    from armcal.calibrator import Calibrator
    from armcal.compensate import compensate_poses, compensate_program
    from armcal.data import Targets
    from armcal.model.robot import parse_robot
    from armcal.simulate import sample_joints, simulate

    for name in ("default", "lm", "hybrid", "default_posonly", "two_sessions"):
        cal = cals[name]
        robot = cal.geometric_.robot
        rng = np.random.default_rng(21)
        n = 10_000 if name == "default" else 1500
        q = sample_joints(robot, n, rng)
        sess = np.array(["s1", "s2"] * (n // 2), dtype=object) if name == "two_sessions" else None
        tgt = np.array(["t1", "t2"] * (n // 2), dtype=object) if name == "two_sessions" else None
        P, R = cal.predict(q, session=sess, target=tgt)
        if name == "default_posonly":
            R = None
        m = 400
        cut = lambda a, k=m: None if a is None else a[:k]  # noqa: E731
        _result(out, f"comp/{name}/free", compensate_poses(cal, Targets(P, R, session=sess, target=tgt)))
        P_b, R_b = cal.predict_base(q[:m], target=cut(tgt))
        _result(out, f"comp/{name}/base", compensate_poses(cal, Targets(P_b, None if R is None else R_b, target=cut(tgt)), frame="base"))
        q0 = q[:m] + rng.normal(0.0, 0.01, size=(m, 6))
        _result(out, f"comp/{name}/start", compensate_poses(cal, Targets(P[:m], cut(R), q=q0, session=cut(sess), target=cut(tgt))))
        _result(out, f"comp/{name}/posonly", compensate_poses(cal, Targets(P[:m], session=cut(sess), target=cut(tgt))))
        conf = np.array(["righty,epositive,wpositive", "lefty", "", "enegative,wnegative"] * (m // 4), dtype=object)
        _result(out, f"comp/{name}/configured", compensate_poses(cal, Targets(P[:m], cut(R), configuration=conf, session=cut(sess), target=cut(tgt))))
        _result(out, f"comp/{name}/program", compensate_program(cal, q[:m], target=cut(tgt)))
        _result(out, f"comp/{name}/far", compensate_poses(cal, Targets(P[:50] * 3.0, cut(R, 50), session=cut(sess, 50), target=cut(tgt, 50))))
        if cal.has_uncertainty:
            _result(out, f"comp/{name}/r95", compensate_poses(cal, Targets(P[:m], cut(R), session=cut(sess), target=cut(tgt)), max_r95_mm=0.05))
    ur, _ = simulate("ur10", "realistic", 200, seed=8)
    ur_cal = Calibrator("ur10", method="lm", identification={"joint_errors": "none"}).fit(ur)
    q = sample_joints(ur_cal.geometric_.robot, 1000, np.random.default_rng(22))
    P, R = ur_cal.predict(q)
    _result(out, "comp/ur10/free", compensate_poses(ur_cal, Targets(P, R)))
    _result(out, "comp/ur10/program", compensate_program(ur_cal, q[:300]))
    arm = parse_robot(KR6_LIKE_TOML, "kr6_like.toml")
    kr, _ = simulate(arm, "realistic", 150, seed=4)
    kr_cal = Calibrator(arm, method="lm", identification={"joint_errors": "none"}).fit(kr)
    q = sample_joints(arm, 600, np.random.default_rng(23))
    q[:100, 4] = np.linspace(-0.02, 0.02, 100)  # wrist singular
    q[100:200, 2] = q[100:200, 2] * 1e-3  # elbow stretched (where the arm's zero is)
    P, R = kr_cal.predict(q)
    _result(out, "comp/kr6/free", compensate_poses(kr_cal, Targets(P, R)))
    _result(out, "comp/kr6/program", compensate_program(kr_cal, q))
    _result(out, "comp/kr6/posonly", compensate_poses(kr_cal, Targets(P[:200])))


def collect() -> dict:
    import torch

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        cals = _calibration(out, Path(tmp))
        _compensation(out, cals)
    return out


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
        return False
    if a.dtype.kind == "f" or a.dtype.kind == "c":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2 or argv[0] not in ("save", "compare"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    mode, path = argv
    path = Path(path)
    out = collect()
    if mode == "save":
        path.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path / "reference.npz", **out)
        print(f"saved {len(out)} arrays to {path / 'reference.npz'}")
        return 0
    with np.load(path / "reference.npz") as z:
        ref = {k: z[k] for k in z.files}
    missing = sorted(set(ref) - set(out))
    extra = sorted(set(out) - set(ref))
    differ = [k for k in sorted(set(ref) & set(out)) if not _equal(ref[k], out[k])]
    for k in differ[:40]:
        print(f"differs: {k}")
    for k in missing[:20]:
        print(f"missing: {k}")
    for k in extra[:20]:
        print(f"new: {k}")
    print(f"{len(ref) - len(differ) - len(missing)} of {len(ref)} arrays equal; {len(differ)} differ, {len(missing)} missing, {len(extra)} new")
    return 1 if differ or missing else 0


if __name__ == "__main__":
    raise SystemExit(main())
