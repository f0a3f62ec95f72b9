"""Planned (I- or D-optimal, ``armcal plan``) against random calibration poses on the virtual TX2-90L.

Run (LM only about 1 minute for ``--lm-joint-errors none``, 3–4 minutes for ``harmonics``, on a
busy 2-core CPU; the 150-pose I-optimal plans with joint errors take most of it)::

    .venv/bin/python benchmarks/plan.py [--sizes 25,60,150] [--seeds 5] [--criteria i,d]
        [--lm-joint-errors none|harmonics|gravity|all] [--plan-joint-errors KIND] [--default-sizes 25] [--no-default]
        [--plan-settings JSON] [--no-random]

``--plan-settings`` passes further :class:`~armcal.identification.design.PlanSettings` (e.g.
``'{"seed": 1}'``: another candidate pool, to see how much one plan's luck weighs); ``--no-random``
skips the random sets, whose figures are below (the planned-only 25-pose run takes about 4 s).

What it does:

1. plans ``n`` poses for each size and criterion with :func:`armcal.identification.design.plan_poses`
   on the *nominal* TX2-90L (full pose, a probe 125 mm out along the flange z axis, the pool
   seeded 0, for the joint errors ``--plan-joint-errors``, by default those LM fits): the plan
   knows nothing of the arm it will be played on, as in a real cell;
2. for each seed, builds the realistic virtual arm (``simulate(robot, "realistic", …)``: DH errors,
   beta, random base and tool, compliance, gear errors, tracker noise) and measures on it, with
   :func:`armcal.simulate.play`, the planned poses and a random set of the same size
   (:func:`armcal.simulate.sample_joints`, seeded per seed and size);
3. calibrates each campaign with LM (``Calibrator(robot, method="lm", identification={"joint_errors":
   …})``) and with the default method (``Calibrator(robot)``), and scores both on 1,000 random test
   poses of the same arm (the full joint range; the plans keep 5° off the limits).

Reported: test position RMSE (mm), mean ± standard deviation over the seeds, min–max, and the mean
fit wall time (s). Targets (from the issue): 25 planned poses give LM within 5 % of 150 random
ones; 25 planned poses beat the mean of the random 25-pose sets by 10 %.

The issue's LM figures (60 random ≈ 150 random ≈ 0.076 mm, 25 random 0.08–0.10 mm) are those of LM
*with the gear harmonics* (``--lm-joint-errors harmonics``: 25 / 60 / 150 random give 0.103 /
0.079 / 0.071 mm here, seed 0 at 150 poses 0.0759); plain LM is at ≈ 0.17 mm, the unmodelled gear
and compliance error, and LM with harmonics and gravity (``all``) at 0.045 / 0.033 / 0.030 mm.

Measured (2026-12, this machine, 2 shared cores; 5 seeds; RMSE mm mean ± std)::

    LM (no joint errors), plans for the same parameters
    poses  I-optimal          D-optimal          random
       25  0.1843 ± 0.0295    0.1854 ± 0.0275    0.2048 ± 0.0318
       60  0.1770 ± 0.0291    0.1778 ± 0.0281    0.1767 ± 0.0278
      150  0.1719 ± 0.0265    0.1746 ± 0.0267    0.1719 ± 0.0269
    I: 25 planned / 150 random = 1.072 (target ≤ 1.05, missed); / 25 random = 0.900 (target ≤ 0.90, at it)

    LM + harmonics, plans for the harmonics too (what LM fits)
       25  0.0842 ± 0.0061    0.0870 ± 0.0065    0.1027 ± 0.0059
       60  0.0721 ± 0.0040    0.0768 ± 0.0037    0.0793 ± 0.0065
      150  0.0706 ± 0.0041    0.0739 ± 0.0044    0.0714 ± 0.0037
    I: 1.179 / 0.820; D: 1.217 / 0.847

    LM + harmonics, plans for the DH parameters only (--plan-joint-errors none): a loser
       25  0.0942 ± 0.0085    0.0968 ± 0.0070
      150  0.0704 ± 0.0043    0.0781 ± 0.0048
    I: 1.319 / 0.918

    LM + harmonics, I-optimal plans for harmonics + gravity (--plan-joint-errors all: the
    τ → ∞ limit of DuMouchel & Jones' model-robust design, the compliance LM does not fit
    counted as potential terms)
       25  0.0775 ± 0.0063                       0.1027 ± 0.0059
      150  0.0706 ± 0.0037                       0.0714 ± 0.0037
    I: 25 planned / 150 random = 1.085 (target ≤ 1.05, missed); / 25 random = 0.754 (met)
    default method at 25 poses on those plans: 0.1806 ± 0.0286 vs random 0.2048 ± 0.0318 (before
    5275d1d: with 25 poses it had too few validation poses and fell back to the LM skeleton
    without joint errors). Since then it chooses the joint errors by 5-fold cross-validation on
    every pose (all, on every seed here; 2026-12-16, ``--default-sizes 25,60``):
       25  0.0371 ± 0.0040 (I)                   0.0450 ± 0.0049 (random)
       60  0.0318 ± 0.0037 (I)                   0.0326 ± 0.0036 (random)
      150  0.0298 ± 0.0034 (I, plan for all)     0.0298 ± 0.0036 (random)
    (the same figures as LM + harmonics + gravity: the networks add nothing here). 25 planned /
    150 random = 1.245 for the default method too: the variance bound below.
    25 planned poses with the default method: half the error of LM + harmonics on 150 random
    poses (0.0714), and 0.824 × the default method on 25 random ones.

The first target (25 planned within 5 % of 150 random) is missed in every variant: 150 random poses
also average the model error that no 25-pose design can, where the fitted model lacks terms.

Tried to close it by principle (2026-12, LM + harmonics, 25 I-optimal poses planned for ``all``,
5 seeds each; the target is ≤ 0.0750 mm = 1.05 × 0.0714; none reached it, so none is in the code;
the variants lived in a scratch copy of ``design.py``). Plan seed = ``PlanSettings.seed``, the
candidate pool; mean ± std over the 5 arms::

    plan seed                                  0                 1                 2
    I-optimal for all (the reference)          0.0775 ± 0.0063   0.0797 ± 0.0046   0.0775 ± 0.0031
    (a) maximin floor: no two poses closer than s (RMS of the joint offsets over the ranges,
        random 25-sets have a mean nearest-neighbour distance of 0.21)
        s = 0.15                               0.0801 ± 0.0033   0.0797 ± 0.0046   0.0827 ± 0.0050
        s = 0.20                               0.0791 ± 0.0051
        s = 0.25                               0.0821 ± 0.0048   0.0784 ± 0.0038   0.0815 ± 0.0045
        s = 0.30                               0.0824 ± 0.0047   0.0872 ± 0.0098   0.0848 ± 0.0037
    (a) compound: among candidates within x of the best I-gain (greedy; improving swaps in the
        exchange), the one farthest from the chosen poses
        x = 0.02                               0.0758 ± 0.0045   0.0808 ± 0.0066   0.0758 ± 0.0048
        x = 0.05                               0.0779 ± 0.0044   0.0810 ± 0.0054   0.0805 ± 0.0061
        x = 0.10                               0.0793 ± 0.0044   0.0857 ± 0.0027   0.0802 ± 0.0023
        x = 0.20                               0.0774 ± 0.0040   0.0784 ± 0.0036   0.0824 ± 0.0049
    (b) DuMouchel & Jones: prior precision 1/τ² on the gravity columns (scaled: 1 ≈ one pose)
        τ = 0.3                                0.0801 ± 0.0052   0.0822 ± 0.0038   0.0780 ± 0.0047
        τ = 1                                  0.0809 ± 0.0069
        τ = 3                                  0.0793 ± 0.0029   0.0777 ± 0.0048   0.0804 ± 0.0041
    (b') Box & Draper IMSE for the harmonics fit: trace(M₁₁⁻¹W₁₁) + r · integrated squared bias
        of the gravity columns (alias M₁₁⁻¹M₁₂ against the use region's), greedy + exchange
        r = 0 (= I-optimal for harmonics)      0.0842 ± 0.0061
        r = 1 / 3 / 10 / 30 / 100 (plan seed 0: 0.0783 / 0.0773 / 0.0794 / 0.0830 / 0.0818)
    (c) no joint margin (margin_deg 0)         0.0792 ± 0.0054   0.0830 ± 0.0071   0.0791 ± 0.0025
    a larger pool (10,000)                     0.0805 ± 0.0048   0.0839 ± 0.0042   0.0824 ± 0.0048

Where the gap comes from (2026-12-16, ``--lm-joint-errors harmonics --plan-joint-errors all --criteria
i --sizes 25,150 --no-default``, then the same with ``--noise-free``: campaigns and test poses
played without tracker noise, everything else the same; 5 seeds)::

                      with tracker noise     no tracker noise
    25 I-optimal      0.0775 ± 0.0063        0.0691 ± 0.0055
    25 random         0.1027 ± 0.0059        0.0913 ± 0.0062
    150 I-optimal     0.0706 ± 0.0037        0.0638 ± 0.0048
    150 random        0.0714 ± 0.0037        0.0648 ± 0.0045
    25 I / 150 random 1.085                  1.067

Without any noise, 25 planned poses are still 1.067 × the 150 random ones: the error the fitted
model has no terms for (the compliance; LM + harmonics fits gear errors only) costs more than the
5 % budget by itself, before the noise variance that the design criteria weigh. No choice of
the 25 poses that only reduces variance can close it; fitting the missing terms does.

With the terms the arm has (LM + harmonics + gravity, ``--lm-joint-errors all --plan-joint-errors
all``; 2026-12-16, 5 seeds) the gap is variance, and it is larger::

                      I-optimal          random
       25             0.0371 ± 0.0040    0.0450 ± 0.0049
       60             0.0318 ± 0.0037    0.0326 ± 0.0036
      150             0.0298 ± 0.0034    0.0298 ± 0.0036
    25 I / 150 random = 1.245; 25 I / 25 random = 0.823

Here the test MSE follows the design criterion: MSE = s + c · trace(M⁻¹W) with s = (0.0284 mm)²
(the test poses' own noise) and c = 2.35e-4 mm² fits all six cells within 3 % (trace(M⁻¹W) as the
planner prints it: 2.42 / 4.80 / 0.769 / 0.972 / 0.292 / 0.339). The 5 % target needs trace ≤ 0.73
at 25 poses. No 25 poses can reach that: trace(M⁻¹W) is convex in the design measure ξ, so every
design of the pool has n · trace ≥ 2φ(ξ) − max_x d(x, ξ) (the equivalence-theorem bound, d the
prediction-variance derivative toward candidate x), which the 150-pose plan puts at 38.7: every
25-pose set has trace ≥ 1.55, test RMSE ≥ 0.0342 mm, 1.15 × the 150 random poses. With 60 free
parameters and 150 residuals, 25 poses cannot average the noise as 150 do. For LM + harmonics
(54 parameters) the same bound is trace ≥ 1.40 at 25 poses; there it does not exclude the target
by itself (a design with the least bias and that variance would sit at ≈ 1.02 ×), but it leaves
a bias excess over 150 random poses of at most (0.017 mm)², against (0.024 mm)² for the I-optimal
25 (noise-free table above).

The spread over plan seeds (0.0775–0.0797 for the reference) is as large as any variant's effect:
none is better than the reference beyond that noise, and the best single cells (0.0758) are still
1.06 × the 150 random poses. A better optimum of the criterion (a larger pool) is *worse* on test:
at 25 poses the test error is set by the error no fitted term describes, not by the noise variance
the criteria measure. Only fitting that error closes the gap (LM with ``all``: 25 random 0.045 mm).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from armcal.calibrator import Calibrator  # noqa: E402
from armcal.errors import ArmcalError  # noqa: E402
from armcal.identification.design import plan_poses  # noqa: E402
from armcal.model.robot import load_robot  # noqa: E402
from armcal.simulate import play, sample_joints, simulate  # noqa: E402

PROBE_MM = (0.0, 0.0, 125.0)  # the middle of the virtual arm's 100-150 mm probes
N_TEST = 1000


def _fit_score(robot, kwargs, meas, test) -> tuple[float, float]:
    """(test position RMSE mm, fit seconds), NaN where the method refuses the campaign."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cal = Calibrator(robot, **kwargs).fit(meas)
    except ArmcalError as exc:
        print(f"  {kwargs} refused {meas.n} poses: {exc}", file=sys.stderr)
        return float("nan"), time.perf_counter() - t0
    return float(cal.score(test)["position_mm"]["rmse"]), time.perf_counter() - t0


def _cell(values) -> str:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return f"{'—':>26}"
    return f"{v.mean():7.4f} ± {v.std():.4f} ({v.min():.3f}–{v.max():.3f})"


def _designs(robot, sizes, criteria, joint_errors, pool, extra=None) -> dict:
    """{(n, label): Plan} planned on the nominal robot, once for all seeds."""
    plans = {}
    for n in sizes:
        for crit in criteria:
            t0 = time.perf_counter()
            p = plan_poses(robot, n, {"tool_mm": PROBE_MM, "pool": pool, "seed": 0, "criterion": crit, "joint_errors": joint_errors, **(extra or {})})
            plans[(n, crit.upper())] = p
            print(f"planned {n:>4} poses {crit.upper()}-optimal (joint errors {joint_errors}) in {time.perf_counter() - t0:5.1f} s: log det {p.planned.log_det:7.3f} "
                  f"(random {p.random.log_det:7.3f}), trace(M⁻¹W) {p.planned.i_optimality:.4f} ({p.random.i_optimality:.4f}), cond {p.planned.condition_number:.2f} ({p.random.condition_number:.2f})", flush=True)
    return plans


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,60,150", help="campaign sizes (poses)")
    ap.add_argument("--seeds", type=int, default=5, help="virtual arms (seeds 0…seeds-1)")
    ap.add_argument("--pool", type=int, default=3000, help="random candidates of the planner")
    ap.add_argument("--criteria", default="i,d", help="design criteria to compare (i, d)")
    ap.add_argument("--lm-joint-errors", default="none", help="joint errors LM identifies (Calibrator identification={'joint_errors': …})")
    ap.add_argument("--plan-joint-errors", default=None, help="joint errors the plan is made for (default: those LM identifies)")
    ap.add_argument("--default-sizes", default=None, help="sizes at which the default method is also fitted (default: all)")
    ap.add_argument("--no-default", action="store_true", help="LM only (the default method trains networks: slower)")
    ap.add_argument("--plan-settings", default=None, help="extra plan settings as JSON, e.g. '{\"spacing\": 0.2}'")
    ap.add_argument("--no-random", action="store_true", help="skip the random sets (their figures are in the docstring)")
    ap.add_argument("--noise-free", action="store_true", help="play the campaigns and the test poses without tracker noise: what is left is the error of the design and of the model's missing terms")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sizes = [int(x) for x in args.sizes.split(",")]
    dsizes = [] if args.no_default else (sizes if args.default_sizes is None else [int(x) for x in args.default_sizes.split(",")])
    lm = f"lm+{args.lm_joint_errors}" if args.lm_joint_errors != "none" else "lm"
    methods = {lm: {"method": "lm", **({"identification": {"joint_errors": args.lm_joint_errors}} if args.lm_joint_errors != "none" else {})}, "default": {}}
    robot = load_robot("staubli_tx2_90l")
    t_all = time.perf_counter()
    plans = _designs(robot, sizes, args.criteria.split(","), args.plan_joint_errors or args.lm_joint_errors, args.pool, json.loads(args.plan_settings) if args.plan_settings else None)
    kinds = [label for (_, label) in plans if _ == sizes[0]] + ([] if args.no_random else ["random"])
    res = {(n, kind, m): [] for n in sizes for kind in kinds for m in methods}
    secs = {key: [] for key in res}
    for seed in range(args.seeds):
        _, truth = simulate(robot, "realistic", 1, seed=seed)
        rng = np.random.default_rng([seed, 7])
        test = play(truth, sample_joints(robot, N_TEST, rng), seed=10_000 + seed, noise=not args.noise_free)
        for n in sizes:
            sets = {kind: plans[(n, kind)].q for kind in kinds if kind != "random"} | ({} if args.no_random else {"random": sample_joints(robot, n, np.random.default_rng([seed, 11, n]))})
            for k, (kind, q) in enumerate(sets.items()):
                meas = play(truth, q, seed=1000 * seed + 10 * n + (1 if kind == "random" else 0), noise=not args.noise_free)  # the random sets' noise as before
                for m, kw in methods.items():
                    if m == "default" and n not in dsizes:
                        continue
                    r, s = _fit_score(robot, kw, meas, test)
                    res[(n, kind, m)].append(r)
                    secs[(n, kind, m)].append(s)
        print(f"seed {seed} done ({time.perf_counter() - t_all:.0f} s)", file=sys.stderr, flush=True)

    shown = [m for m in methods if m != "default" or dsizes]
    print(f"\nStaubli TX2-90L, realistic virtual arm{', no tracker noise' if args.noise_free else ''}, test position RMSE (mm) on {N_TEST} random poses; {args.seeds} seeds: mean ± std (min–max), mean fit time")
    print(f"{'poses':>5} {'set':<8}" + "".join(f"{m + ' RMSE mm':>30}{'fit s':>7}" for m in shown))
    for n in sizes:
        for kind in kinds:
            print(f"{n:>5} {kind:<8}" + "".join(f"{_cell(res[(n, kind, m)]):>30}{np.mean(secs[(n, kind, m)]) if secs[(n, kind, m)] else float('nan'):7.1f}" for m in shown))
    if 25 in sizes and 150 in sizes and not args.no_random:
        r25, r150 = (np.nanmean(res[(n, "random", lm)]) for n in (25, 150))
        for kind in kinds[:-1]:
            p25 = np.nanmean(res[(25, kind, lm)])
            print(f"{lm}, {kind}: 25 planned / 150 random = {p25 / r150:.3f} (target ≤ 1.05); 25 planned / 25 random = {p25 / r25:.3f} (target ≤ 0.90)")
    print(f"total wall time {time.perf_counter() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
