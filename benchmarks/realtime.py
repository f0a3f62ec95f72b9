"""Real-time speed of a calibrated model: one pose, batches, and compensation, each beside a plain
NumPy forward pass of the same networks on the same input (run in the same process).

    .venv/bin/python benchmarks/realtime.py [MODEL_DIR] [--repeat N] [--threads 2] [--batch 100000]

Without MODEL_DIR a paper-sized hybrid model (MLPs 90-256-128-64-3 and 90-512-256-128-64-9) is
fitted for one epoch on a simulated Stäubli TX2-90L: the timings depend on the network sizes,
not on how well the model is trained. Each figure is the best of ``--repeat`` runs; the load
average (``/proc/loadavg``) is printed beside it, since the machine may be shared. The NumPy
reference (:class:`NumpyForward`) reads the weights from the model, checks its result against
``Calibrator.predict_base`` and is timed on the same input.

Measured (issue #12 point 5; the shared 2-core Xeon VM, torch 2.13 CPU, the default model,
``--targets 0``; "before" is 8115ef6: this session's first run and a rerun right after the
"after" run, load in brackets):

    ===========================================  ========================  ========================
    figure                                       before                    after
    ===========================================  ========================  ========================
    numpy reference, 1 pose                      0.413–0.414 ms (0.3–1.2)  0.242 ms (0.65)
    Calibrator.predict, 1 pose                   0.71 ms, 1.72–1.73×       0.163 ms, 0.67× (0.65)
    Calibrator.predict_base, 1 pose              0.67–0.70 ms, 1.62–1.68×  0.160 ms, 0.66× (0.65)
    TorchScript file, 1 pose                     0.34–0.54 ms, 0.82–1.31×  0.196 ms, 0.81× (0.65)
    Calibrator.predict, 100000 poses, 2 threads  106,000–110,000/s (1.1)   99,000–126,000/s (1.1–1.6)
    ===========================================  ========================  ========================

The machine was never idle: one-pose times moved by up to 2× between runs a minute apart (the
same code gave predict 0.16–0.39 ms at loads 0.65–1.8), so the in-process figures are the firmer
ones. Per call (2,000 single calls each, interleaved in one process): predict 365 → 145 µs at
best and 1.7× → 0.75× the NumPy reference by median; the TorchScript file of the old code 246
µs at best, the new one 166 µs (medians 257 → 178 µs). Batched, in one process (load 0.4–0.7),
which the table's spread hides: chunks of 4,096 poses 119,000/s on 2 threads and 78,000/s on 1,
chunks of 16,384 (before) 101,000/s and 68,000/s. Where one pose's time goes now (TorchScript
file, each piece scripted alone): the two MLPs ~55 µs, the SVD layer (``special_procrustes``:
SVD, a determinant, the sign fix) ~39 µs, the chain ~20 µs, the encoding ~12 µs; in a batch the
float32 MLPs take ~45 % of the time, the batched 3×3 SVD ~20 %, the float64 encoding ~10 %.

Compensation (``--compensation-only``; targets without start joints, the geometric IK in closed
form then the model's solve; one torch thread; "before" is 44bf9f5, run alternately with the
"after" code in the same minutes, load 2.0–2.4):

    ===========================================  ========================  ========================
    figure                                       before                    after
    ===========================================  ========================  ========================
    compensate, 1 target (best / median)         10.0–12.8 / 12.3–13.9 ms  2.9–3.3 / 3.3–3.7 ms
    compensate, 10,000 targets (best / median)   6,600–7,000 / 6,400–6,800/s  9,700–10,000 / 9,200–9,400/s
    ===========================================  ========================  ========================

Where one target's ~3 ms go now: the model's two ``predict_base`` passes ~0.4 ms, the closed
form ~0.25 ms, the skeleton polish and the model's solve (NumPy LM iterations, NumPy FK and
Jacobian) ~1 ms, the refusal checks ~0.2 ms, the rest is bookkeeping of many small NumPy calls.
A caller on two torch threads pays ~1 ms more per call: the compensation runs on one, and
switching torch's pool costs that on the loaded machine.

Second round (issue #12 point 5, "before" is 0ebc5d8, run alternately with the "after" code in
the same two minutes, ``--repeat 7`` and ``--repeat 200``, load 0.7–0.9 and rising; the machine
was shared, so one-target figures moved by up to 1.3× between runs a minute apart):

    ===========================================  ==========================  ==========================
    figure                                       before                      after
    ===========================================  ==========================  ==========================
    compensate, 1 target (best / median)         2.86–4.11 / 3.14–4.35 ms    2.48–2.96 / 2.87–3.16 ms
    compensate, 10,000 targets (best / median)   9,280–10,650 / 8,680–10,600/s  8,370–10,880 / 8,340–9,820/s
    ===========================================  ==========================  ==========================

In one quieter stretch (load ~0.6) the "after" code gave 2.37–2.39 / 2.64 ms three runs in a
row (``--repeat 200``); the 10,000-target figures are within the noise of each other. What went:
the Jacobian of the skeleton polish's accepted step from the link frames its forward pass just
made, the refusal checks' det J and configuration flags from one pass of frames, the NumPy
Jacobian (70 → 36 µs) and rotation log with fewer operations, the closed form's links from kept
cos/sin parts (438 → ~200 µs a target), the 2π wrapping without take_along_axis (38 → 14 µs, four
calls a target), limits, default settings and configuration texts kept instead of rebuilt, norms
without np.linalg.norm's checks, predict_base called without labels when every row is the
model's first target. Where one target's ~2.4 ms go now (perf_counter around the pieces): the
model's two predict_base passes ~0.3–0.45 ms (the networks), the closed form ~0.2 ms, the skeleton
polish (one damped step: two chains, one Jacobian, the solver's bookkeeping) ~0.33 ms, the model's
solve beside its predict_base passes ~0.25 ms, the refusal checks ~0.19 ms, the tracker→base
mapping ~0.08 ms; the rest is the bookkeeping of the IK jobs (configuration flags of the eight
closed-form solutions, the polished solution's flags, choosing nearest to home). The 2 ms goal was
not reached.

Third round (2026-12-16): the model ``armcal calibrate`` fits, the hybrid with its residual GP
stack (``--residual-gp --poses 2000``: 2,000 simulated poses, the GPs condition on all of them,
the size of a real campaign; ``--targets 1000 --repeat 5 --batch 20000``), "before" is c89a217
(run with ``PYTHONPATH`` on its source), "after" the few-pose NumPy pass of the stack, the GP
means and variances in NumPy up to 16 rows, the radius quantile's cached rule and Satterthwaite
start, and compensation asking only for the position radius. The reference here is the hybrid's
NumPy pass plus the stack's GP means written out in NumPy (:class:`_StackReference`)::

    ==========================================  =====================  ====================
    figure (stack model, 2,000 GP poses)        before (load 0.9–1.4)  after (load 1.1–1.5)
    ==========================================  =====================  ====================
    Calibrator.predict, 1 pose                  6.49 ms, 2.35×         1.99 ms, 0.58×
    TorchScript file, 1 pose                    2.55 ms                2.45 ms
    Calibrator.pose_uncertainty, 1 pose         24.9 ms                15.2 ms
    Calibrator.predict, 20000 poses, 2 threads  3,520/s                3,482/s
    compensate, 1 target (best)                 57.9 ms                19.9 ms
    compensate, 1000 targets (best)             446/s                  746/s
    ==========================================  =====================  ====================

A rerun after the GP means' in-place kernel (no autograd: one (N, n) buffer; load 1.1–1.3):
predict 1.41 ms a pose, TorchScript 1.86 ms, 6,790 poses/s batched (2.3× the 3,482/s above in
one process, old and new kernels interleaved: 2,222–2,343 → 5,083–5,283/s on 8,192 poses),
pose_uncertainty 14.5 ms, compensation 29.3 ms for the benchmark's one target (19.4–20.0 ms a
target on 30 others, 12.1–14.5 ms with ``uncertainty=False``) and 719 targets/s. Then a stack member
that weighs 0 in a part stopped computing its variance there (the radii bit-identical): on this
model, whose networks' member weighs 0 in position, pose_uncertainty went from 13.3–15.0 to
10.5–13.2 ms (both radii) and from 7.0–7.7 to 4.0–5.2 ms (position only), old and new
interleaved in one process at load 0.4. And the stacked pose stopped evaluating such a member's GP: batched
prediction 6,555–7,482 → 8,579–10,105 poses/s (8,192 poses, 2 threads) and one pose 1.32–1.57 →
1.24–1.28 ms, interleaved at load 0.9–1.0, the poses bit-identical.

The same day's machine was about 3× slower than in the rounds above: the NumPy reference took
0.77–0.87 ms a pose (0.242 ms before), and the code of the second round's "after" column, rerun
unchanged, compensated one target in 7.07 ms (2.4 ms then) and 2,736 targets/s. The paper-sized
hybrid that day (load 1.4–1.65): predict 0.588 ms a pose (0.68× the reference), TorchScript
0.763 ms, 43,547 poses/s batched, compensation 7.68 ms a target and 2,237 targets/s. The
absolute goals are those of a quieter machine; the ratios to the reference are the firmer figures.

Fourth round (2026-12-16, the same ~3× slower machine; "before" is 14d1986, run alternately with
the "after" code, load 0.3–1.3; ``--targets 10000 --batch 100000 --repeat 5``, two runs each
unless one figure is shown). The default model of ``armcal calibrate`` on an arm with gear
errors keeps a joint-error model (harmonics + gravity: ``all`` on the realistic simulation), and
such a model sent every prediction of a few poses down the torch pass: ``--joint-errors all``
now fits that model, and the joint-error features got a NumPy twin. Batched, the SVD layer of
an inference pass is the scaled Newton polar iteration instead of one LAPACK SVD per matrix
(the same rotations to 5e-15)::

    ==========================================  ========================  ========================
    figure                                      before                    after
    ==========================================  ========================  ========================
    joint errors "all": predict, 1 pose         5.09–5.51 ms, 2.9–3.8×    0.87–0.91 ms, 0.33–0.62×
    joint errors "all": TorchScript, 1 pose     2.05–3.08 ms, 1.3–1.9×    1.18 ms, 0.82× (one run)
    joint errors "all": 100000 poses, 2 thr.    39,576–41,241/s           66,817/s (one run)
    joint errors "all": compensate, 1 target    19.3–36.7 ms              7.7–10.5 ms
    joint errors "all": 10000 targets           4,555–5,360/s             5,811–6,226/s
    no joint errors: predict, 1 pose            0.56–0.69 ms, 0.73–0.90×  0.56–0.57 ms, 0.71–0.76×
    no joint errors: 100000 poses, 2 threads    49,087–55,313/s           64,370/s (one run)
    no joint errors: compensate, 1 target       7.1–10.5 ms               6.9–12.9 ms
    no joint errors: 10000 targets              4,193–5,293/s             4,684–5,038/s
    ==========================================  ========================  ========================

(ratios to the NumPy reference of the same model, which with joint errors evaluates them too:
1.46–2.66 ms a pose, 0.76–0.79 ms without; the one-target rows are the noisiest: in one process,
alternately, the same code gave 7.1–10.4 ms a target.) In one process, the SVD layer alone (the iteration
switched off and on, load 1.2–1.4): 100,000 poses 32,354–48,627 → 76,134–78,875/s without joint
errors and 30,054–40,183 → 44,843–60,065/s with them. The compensation's batches gained from
the edge rows' nearest-first polish too (2,000 targets of the joint-error model, alternate
processes: 3,582–4,682 → 3,907–5,605/s); the one-target time of a model without joint errors
did not move measurably (the cuts there, one chain fewer per target, are below the machine's
noise). In reference units the one target is ~9.3× the NumPy pose (7.1 / 0.76 ms): on the
machine of the first rounds (0.242 ms) that is ~2.3 ms, still above the 2 ms goal. The
TorchScript row is after the joint-error features went batched (a few operations instead of
~130 per-feature ones; 1.83–2.06 ms with the per-feature ones).

``armcal calibrate``'s model of such an arm, the stack with joint errors (``--residual-gp --poses
2000 --joint-errors all --targets 1000 --batch 20000``, one run each, load 0.8–1.1): predict
10.7 → 0.94 ms a pose (7.3× → 0.61× the reference), 23,503 → 44,399 poses/s batched,
compensation 43.2 → 14.2 ms a target with its radius and 2,033 → 2,250 targets/s.

Fifth round (2026-12-16, the same machine; one-target compensation). Runs minutes apart could
not tell a 20 % change from the machine's drift, so ``benchmarks/ab_compensate.py`` measures it:
one worker process per source tree, pinned to one core, the workers taking turns block by block
(30 single targets of this benchmark's sampling, or its 10,000 targets at once). "r2" is ce4116b,
the code of the second round's "after" column; "before" is 873e52a (the fourth round). What went,
all inside the solve's fixed cost per call (~150 NumPy calls of a few µs each for one row): the
solver's callbacks take and give NumPy arrays (no tensor wrapping), its cost and tolerance test
from one pass of sums, the switch to the exact Jacobian tested only after a poor step, the
rotation log by flat indexing, λ added on the diagonal in place; the compensation's tools and
tracker→base mapping without torch, the closed form without ``np.stack`` / ``np.clip``, reductions
as array methods, the 2π wrap returning at once where every joint is inside its limits and within
half a turn of home, the refusal rules applied as one mask, one target's nearest job by argmin, the
reach bound and closed-form structure kept per robot. Each change gives the same joints,
statuses and reasons bit for bit on 1,180 compensations (single targets, position-only, with start
joints, requested configurations, 100- and 400-row batches; with and without joint errors)::

    =========================================  ======================  ======================  ======================
    figure (best / 2nd decile of the blocks'   r2                      before                  after
    bests / median of their medians)
    =========================================  ======================  ======================  ======================
    1 target, no joint errors                  7.91 / 8.11 / 12.80 ms  7.89 / 8.20 / 13.43 ms  5.96 / 6.21 / 10.15 ms
    1 target, joint errors "all"               —                       12.75 / 13.19 / 16.17   10.37 / 10.76 / 12.88
    10,000 targets, no joint errors            3.19 s (3,138/s)        2.83 s (3,534/s)        2.59 s (3,866/s)
    10,000 targets, joint errors "all"         —                       2.43 s                  2.26 s
    =========================================  ======================  ======================  ======================

After / r2, per round (median): one target 0.78 (0.76 in the run before the last commit, 0.77–0.81
in earlier runs of intermediate commits), 10,000 targets 0.82 (0.72 in an earlier run); after /
before with joint errors: 0.82 and 0.94. r2 compensated one target in 2.48–2.96 ms at best (2.37–2.39
ms in a quiet stretch) and 8,370–10,880 targets/s on the machine of the first rounds. Scaled by these
ratios, the code now would take ~1.8–2.3 ms a target there (~1.85 ms against the quiet stretch) and
compensate ~10,200–15,000 targets/s: the 2 ms goal is met only at the low end of that estimate, and
I could not measure it there. The scaling assumes the work scales alike; on this machine the two
model passes a target needs (~0.7 ms each here, 0.16 ms there) slowed more than the Python-level
bookkeeping, so their share is smaller there than the 25 % it is here. Where one target's ~6 ms go
now: the model's two passes ~1.4 ms, the model's solve beside them ~0.9 ms, the skeleton polish
~0.8 ms, the closed form ~0.5 ms and its candidates' flags ~0.15 ms, the jobs' bookkeeping ~0.4
ms, the refusal checks ~0.4 ms, the frames and result ~0.3 ms.

Sixth round (2026-12-16, the same machine, slower still: the NumPy reference took 0.76–1.53 ms a
pose, 3–6× the first rounds' 0.242 ms). The compensation rows got their own reference: each call
is timed right after the NumPy reference on the same poses (one pose: the best of 20 calls), so
both meet the machine in the same moments, and "vs numpy" says how many reference poses a target
costs. Over six runs one target cost 7.6–9.0 reference poses at best (6.8–10.6 ms), and 10,000
targets 6.3–7.8× the reference's pass over the same 10,000 poses. At the first rounds' 0.242 ms a
pose that is ~1.8–2.2 ms a target: the 2 ms goal is still not shown. The same day compensation
began to serve the targets next to a singularity that it refused (docs/configurations.md); against
5cfc623 in ``benchmarks/ab_compensate.py``: one target 0.97 (per-round median: the fallbacks cost
nothing where every row is served), 10,000 targets 1.02–1.08 without joint errors and 1.10 with
them (this benchmark's 10,000 hold 6 and 2 such targets, refused before, served now; 1.17 before
the model's exact Jacobian went from autograd to central differences).

What a stack costs: its GPs condition on every training pose, so a pose's mean costs O(n) and its
radius O(n²) (a triangular solve per GP part: ~3.5 ms per part at n = 2,000 here); batched
prediction is bound by the (poses × n) Matérn kernels of the four GP parts. A real-time caller
that needs no radius passes ``uncertainty=False`` to :func:`armcal.compensate.compensate_poses`.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from armcal.model.joint_errors import HARMONICS, TOOL_LEVER_MM


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def best(fn, repeat: int, inner: int = 1) -> float:
    """Best wall time of ``fn()`` in seconds (per call: ``inner`` calls per run)."""
    fn()  # warm-up
    t = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        t = min(t, (time.perf_counter() - t0) / inner)
    return t


# ----------------------------------------------------------------------------------------------
# The NumPy reference: FK + encoding + MLPs + SVD, weights read from the model


def _mlp_layers(state: dict, prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    idx = sorted({int(k[len(prefix):].split(".")[0]) for k in state if k.startswith(prefix) and k.endswith(".weight")})
    return [(state[f"{prefix}{i}.weight"].astype(np.float32), state[f"{prefix}{i}.bias"].astype(np.float32)) for i in idx]


def _mlp(x: np.ndarray, layers) -> np.ndarray:
    for k, (W, b) in enumerate(layers):
        x = x @ W.T + b
        if k < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


class NumpyForward:
    """``T_base_target`` (N, 4, 4) mm of a hybrid model (standard or modified DH, with or without
    a joint-error model), written with NumPy only from the model's DH table, joint-error
    coefficients, tool, scalers and weights."""

    def __init__(self, cal, target=None):
        geo = cal.geometric_
        self.joints = geo.joints
        self.dh = geo.robot.dh_table().numpy()
        self.convention = geo.robot.convention
        self.tool = np.asarray(next(iter(geo.tools.values())) if target is None else geo.tools[target])
        nets = cal.networks_
        st = nets.to_arrays()
        self.x_mean, self.x_std, self.p_mean, self.p_std = st["x_mean"], st["x_std"], st["p_mean"], st["p_std"]
        self.pos = _mlp_layers(st, "position.net.") if cal.kept_.get("position") == "network" else None
        self.rot = _mlp_layers(st, "orientation.net.") if cal.kept_.get("orientation") == "network" and nets.has_orientation else None
        if self.rot is not None:
            self.R0, self.S = st["orientation.R0"], st["orientation.S"]
        m = 2 * self.dh.shape[0]
        self.iu = np.triu_indices(m)
        self.region = None if cal.region_ is None else (cal.region_.center, cal.region_.half_width)
        self.stack = None if getattr(cal, "stack_", None) is None else _StackReference(cal.stack_)

    @staticmethod
    def _frames(q: np.ndarray, dh: np.ndarray, convention: str) -> list[np.ndarray]:
        """The cumulative link frames ``T_base_i`` (N, 4, 4), i = 1…n, of the DH table ``dh``."""
        n = len(q)
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        frames = []
        for i, (a, alpha, d, theta, beta) in enumerate(dh):
            th = q[:, i] + theta
            ct, st = np.cos(th), np.sin(th)
            ca, sa, cb, sb = math.cos(alpha), math.sin(alpha), math.cos(beta), math.sin(beta)
            L = np.zeros((n, 4, 4))
            if convention == "standard":  # Rz(θ)·Tz(d)·Tx(a)·Rx(α)·Ry(β)
                Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
                Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
                Rz = np.zeros((n, 3, 3))
                Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = ct, -st, st, ct, 1.0
                L[:, :3, :3] = Rz @ (Rx @ Ry)
                L[:, :3, 3] = np.stack([a * ct, a * st, np.full(n, d)], axis=-1)
            else:  # Rx(α)·Tx(a)·Ry(β)·Rz(θ)·Tz(d)
                Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
                Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
                Rz = np.zeros((n, 3, 3))
                Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = ct, -st, st, ct, 1.0
                R = (Rx @ Ry) @ Rz
                L[:, :3, :3] = R
                L[:, :3, 3] = Rx @ np.array([a, 0.0, 0.0]) + R[:, :, 2] * d
            L[:, 3, 3] = 1.0
            T = T @ L
            frames.append(T)
        return frames

    def _fk(self, q: np.ndarray) -> np.ndarray:
        return self._frames(q, self.dh, self.convention)[-1] @ self.tool

    def _joint_delta(self, q: np.ndarray) -> np.ndarray:
        """(N, n) δq (rad) of the joint-error model (armcal.model.joint_errors), its features in
        their order: sin/cos of k·q_j, then the gravity torque ``(z_j × (p − o_j)) · ĝ`` (m) of
        each point p downstream of joint j on the reference table's frames; each feature times
        its coefficient, added onto its joint."""
        J = self.joints
        n, cols = q.shape[1], []
        if "harmonics" in J.kinds:
            kq = q[:, :, None] * np.asarray(HARMONICS, dtype=np.float64)  # (N, n, orders)
            cols.append(np.stack([np.sin(kq), np.cos(kq)], axis=-1).reshape(len(q), -1))
        if "gravity" in J.kinds:
            frames = np.stack(self._frames(q, J.reference_dh, J.convention), axis=1)  # (N, n, 4, 4)
            points = np.concatenate([np.zeros((len(q), 1, 3)), frames[:, :, :3, 3], (frames[:, -1, :3, 3] + TOOL_LEVER_MM * frames[:, -1, :3, 2])[:, None]], axis=1)
            eye = np.broadcast_to(np.eye(4), (len(q), 1, 4, 4))
            axes = frames if J.convention == "modified" else np.concatenate([eye, frames[:, :-1]], axis=1)
            jj = np.array([j for j in range(n) for p in range(j + 1, n + 2)])
            pp = np.array([p for j in range(n) for p in range(j + 1, n + 2)])
            z, o = axes[:, :, :3, 2][:, jj], axes[:, :, :3, 3][:, jj]  # (N, pairs, 3) the axis of joint j and a point on it
            tau = (np.cross(z, points[:, pp] - o) * 1e-3) @ np.asarray(J.gravity, dtype=np.float64)
            cols.append(np.where(np.abs(tau) < 1e-12, 0.0, tau))
        phi = np.concatenate(cols, axis=1)
        delta = np.zeros_like(q)
        np.add.at(delta, (slice(None), J.joint_index), phi * J.coefficients)
        return delta

    def __call__(self, q: np.ndarray) -> np.ndarray:
        T = self._fk(q if self.joints is None else q + self._joint_delta(q))  # the arm sits at q + δq(q)
        P, R = T[:, :3, 3], T[:, :3, :3]
        P_t, R_t = P, R
        sc = np.stack([np.sin(q), np.cos(q)], axis=-1).reshape(len(q), -1)
        x = ((np.concatenate([sc, sc[:, self.iu[0]] * sc[:, self.iu[1]]], axis=-1) - self.x_mean) / self.x_std).astype(np.float32)
        w = np.ones(len(q))
        if self.region is not None:
            c, h = self.region
            dq = np.mod(q - c + np.pi, 2 * np.pi) - np.pi
            w = np.clip(1.0 - np.maximum(np.abs(dq) - h, 0.0).max(axis=-1) / math.radians(10.0), 0.0, 1.0)
        if self.pos is not None:
            P = P + (self.p_mean + self.p_std * _mlp(x, self.pos).astype(np.float64)) * w[:, None]
        if self.rot is not None:
            M = self.R0 + self.S * _mlp(x, self.rot).astype(np.float64).reshape(-1, 3, 3)
            U, _, Vh = np.linalg.svd(M)
            d = np.sign(np.linalg.det(U @ Vh))
            U[:, :, 2] *= d[:, None]
            dR = U @ Vh
            if np.any(w < 1.0):  # Exp(w·Log ΔR) via scipy-free Rodrigues
                from scipy.spatial.transform import Rotation

                dR = Rotation.from_rotvec(Rotation.from_matrix(dR).as_rotvec() * w[:, None]).as_matrix()
            R = dR @ R
        if self.stack is not None:
            P, R = self.stack(q, P_t, R_t, P, R)
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3], out[:, :3, 3], out[:, 3, 3] = R, P, 1.0
        return out


class _StackReference:
    """The residual stack's combination (:mod:`armcal.learning.stack`) written out in NumPy and
    SciPy from the members' GP state: the posterior means ``k(x, X)·α·std + mean`` on
    ``x = [sin q, cos q]`` and the weighted average of the two corrections over the skeleton."""

    def __init__(self, stack):
        from scipy.spatial.transform import Rotation

        self.Rot = Rotation
        self.w = stack.weight_
        self.applied = stack.applied_
        self.orientation = bool(stack.orientation_)
        members = [stack.skeleton_gp_] + ([] if stack.model_gp_ is None else [stack.model_gp_])
        self.parts = [[self._part(getattr(m, name)) if getattr(m, name) is not None else None for name in ("position_", "orientation_")] for m in members]

    @staticmethod
    def _part(g):
        return (np.asarray(g.X), np.stack([a.numpy() for a in g._alpha], 1), np.exp(np.asarray(g.log_ls[0])), math.exp(g.log_sf2[0]), g.kernel, g.y_std, g.y_mean)

    @classmethod
    def _mean(cls, x, part, chunk: int = 4096):
        if len(x) > chunk:  # bounded memory: an (N, n) kernel matrix per chunk
            return np.concatenate([cls._mean(x[i : i + chunk], part) for i in range(0, len(x), chunk)])
        X, alpha, ls, sf2, kernel, y_std, y_mean = part
        a, b = x / ls, X / ls
        d2 = np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)
        k = sf2 * ((1 + np.sqrt(5 * d2) + 5 * d2 / 3) * np.exp(-np.sqrt(5 * d2)) if kernel == "matern52" else np.exp(-0.5 * d2))
        return (k @ alpha) * y_std + y_mean

    def __call__(self, q, P_t, R_t, P_n, R_n):
        x = np.concatenate([np.sin(q), np.cos(q)], axis=1)
        skel, model = self.parts[0], (self.parts[1] if len(self.parts) > 1 else None)
        P, R = P_n, R_n
        if self.applied["position"]:
            w = self.w["position"]
            P = P_t + (1 - w) * self._mean(x, skel[0]) + (w * (P_n + self._mean(x, model[0]) - P_t) if model else 0.0)
        if self.orientation and self.applied.get("orientation"):
            w, log = self.w["orientation"], lambda M: self.Rot.from_matrix(M).as_rotvec()
            psi = (1 - w) * self._mean(x, skel[1])
            if model:
                psi = psi + w * log(self.Rot.from_rotvec(self._mean(x, model[1])).as_matrix() @ R_n @ np.swapaxes(R_t, 1, 2))
            R = self.Rot.from_rotvec(psi).as_matrix() @ R_t
        return P, R


# ----------------------------------------------------------------------------------------------


def _model(path, residual_gp: bool = False, poses: int = 400, joint_errors: str = "none"):
    from armcal.calibrator import Calibrator, load
    from armcal.model.robot import load_robot
    from armcal.simulate import simulate

    if path:
        return load(path)
    robot = load_robot("staubli_tx2_90l")
    meas, _ = simulate(robot, "realistic", poses, seed=1)
    return Calibrator(robot, method="hybrid", params={"max_epochs": 1}, identification={"joint_errors": joint_errors}, keep_better=False, residual_gp=residual_gp).fit(meas)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?", help="model directory (default: a paper-sized model fitted for one epoch on simulated data)")
    ap.add_argument("--repeat", type=int, default=7, help="runs per figure; the best is shown (default 7)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads for the batched figures (default 2)")
    ap.add_argument("--batch", type=int, default=100_000, help="poses in the batched figure (default 100000)")
    ap.add_argument("--targets", type=int, default=10_000, help="targets in the compensation figure (default 10000; 0 skips it)")
    ap.add_argument("--compensation-only", action="store_true", help="only the compensation figures (skips the predict / TorchScript ones)")
    ap.add_argument("--start-joints", action="store_true", help="the compensated targets carry start joints (a program's, 0.01 rad off the targets' own): no geometric IK")
    ap.add_argument("--residual-gp", action="store_true", help="fit the model armcal calibrate fits: the hybrid and its residual stack (the GP means and radii scale with the training poses: see --poses)")
    ap.add_argument("--poses", type=int, default=400, help="simulated poses of the fitted model (default 400; 70 %% train its networks and GPs)")
    ap.add_argument("--joint-errors", default="none", choices=("none", "harmonics", "gravity", "all"),
                    help="joint-error model of the fitted model (default none, as in the rounds above; 'all' is what armcal calibrate keeps on the realistic simulation of the paper's robot)")
    args = ap.parse_args(argv)

    from armcal.export import export_torchscript
    from armcal.simulate import sample_joints

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    cal = _model(args.model, args.residual_gp, args.poses, args.joint_errors)
    robot = cal.geometric_.robot
    rng = np.random.default_rng(0)
    q1 = sample_joints(robot, 1, rng)
    qb = sample_joints(robot, args.batch, rng)
    ref = NumpyForward(cal)
    P, R = cal.predict_base(qb[:2000])
    Tn = ref(qb[:2000])
    err_mm = float(np.abs(Tn[:, :3, 3] - P).max())
    with tempfile.TemporaryDirectory() as d:
        ts = torch.jit.load(str(export_torchscript(cal, Path(d) / "m.pt")))
    qt1 = torch.as_tensor(q1)
    with torch.inference_mode():
        err_ts = float((ts(qt1) - torch.as_tensor(ref(q1))).abs().max())

    rows = []

    def row(name, seconds, n, ref_seconds=None, goal=""):
        ratio = "" if ref_seconds is None else f"{seconds / ref_seconds:.2f}×"
        rows.append((name, f"{seconds * 1e3:.3f} ms", f"{n / seconds:,.0f}/s", ratio, goal, loadavg()))

    if args.compensation_only:
        _compensation_rows(cal, robot, rng, args, row)
        return _print(cal, robot, err_mm, err_ts, rows)
    torch.set_num_threads(1)
    t_np1 = best(lambda: ref(q1), args.repeat, 200)
    row("numpy reference, 1 pose", t_np1, 1)
    row("Calibrator.predict_base, 1 pose", best(lambda: cal.predict_base(q1), args.repeat, 200), 1, t_np1, "≤3× ref, <0.2 ms")
    row("Calibrator.predict, 1 pose", best(lambda: cal.predict(q1), args.repeat, 200), 1, t_np1, "≤3× ref, <0.2 ms")

    def run_ts():
        with torch.inference_mode():
            ts(qt1)

    row("TorchScript file, 1 pose", best(run_ts, args.repeat, 200), 1, t_np1, "≤3× ref, <0.2 ms")
    if cal.has_uncertainty:
        row("Calibrator.pose_uncertainty, 1 pose", best(lambda: cal.pose_uncertainty(q1), args.repeat, 50), 1, None, "")

    torch.set_num_threads(args.threads)
    cal.num_threads = args.threads
    t_npb = best(lambda: ref(qb), max(2, args.repeat // 2))
    row(f"numpy reference, {args.batch} poses", t_npb, args.batch)
    row(f"Calibrator.predict, {args.batch} poses ({args.threads} threads)", best(lambda: cal.predict(qb), max(2, args.repeat // 2)), args.batch, t_npb, "≥100,000/s")
    _compensation_rows(cal, robot, rng, args, row)
    return _print(cal, robot, err_mm, err_ts, rows)


def _compensation_rows(cal, robot, rng, args, row) -> None:
    """One target (best and median of max(--repeat, 30) calls) and ``--targets`` targets (best and
    median of 3 calls), each solved from the geometric IK (no start joints; with
    ``--start-joints`` from joints 0.01 rad off the target's own), called on one torch
    thread as a real-time caller would: the compensation runs on one thread anyway, and from a
    caller on two, each call first switches torch's pool (~1 ms on the loaded 2-core machine).

    Each compensation call is timed right after the NumPy reference on the same poses (one pose:
    the best of 20 calls; the targets: one call), so both meet the machine in the same moment;
    "vs numpy" is the ratio of the bests (and of the medians): how many reference poses one
    target costs, a figure that moves far less with the machine's load than either time."""
    if not args.targets:
        return
    torch.set_num_threads(1)
    cal.num_threads = 1
    from armcal.compensate import compensate_poses
    from armcal.data.targets import Targets
    from armcal.simulate import sample_joints

    qc = sample_joints(robot, args.targets, rng)
    Pc, Rc = cal.predict(qc)
    q0 = qc + rng.normal(0.0, 0.01, size=qc.shape) if args.start_joints else None  # a program's joints, ~0.6° off
    many, one = Targets(Pc, Rc, q=q0), Targets(Pc[:1], Rc[:1], q=None if q0 is None else q0[:1])
    ref = NumpyForward(cal)
    r1, t1 = _interleaved(lambda: ref(qc[:1]), lambda: compensate_poses(cal, one), max(args.repeat, 30), inner=20)
    row("compensate, 1 target, best", min(t1), 1, min(r1), "≤2 ms")
    row("compensate, 1 target, median", float(np.median(t1)), 1, float(np.median(r1)), "≤2 ms")
    rn, tn = _interleaved(lambda: ref(qc), lambda: compensate_poses(cal, many), 3)
    row(f"compensate, {args.targets} targets, best", min(tn), args.targets, min(rn), "≥10,000/s")
    row(f"compensate, {args.targets} targets, median", float(np.median(tn)), args.targets, float(np.median(rn)), "≥10,000/s")


def _interleaved(reference, fn, repeat: int, inner: int = 1) -> tuple[list[float], list[float]]:
    """Wall times (s) of ``repeat`` rounds, each the reference (best of ``inner`` calls) then one
    call of ``fn()``, after one warm-up call of each: ``(reference times, fn times)``."""
    reference()
    fn()
    ref_t, out = [], []
    for _ in range(repeat):
        ref_t.append(min(_wall(reference) for _ in range(inner)))
        out.append(_wall(fn))
    return ref_t, out


def _wall(fn) -> float:
    """Wall time (s) of one call of ``fn()``."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _print(cal, robot, err_mm, err_ts, rows) -> int:
    kind = cal.method + (f" + residual stack ({len(cal.stack_.skeleton_gp_.position_.X)} GP poses)" if getattr(cal, "stack_", None) is not None else "")
    print(f"model: {kind} on {robot.name}; numpy reference vs predict_base: max |ΔP| = {err_mm:.2e} mm; TorchScript vs numpy: {err_ts:.2e}")
    widths = [max(len(str(r[i])) for r in rows + [("what", "time", "rate", "vs numpy", "goal", "load")]) for i in range(6)]
    for r in [("what", "time", "rate", "vs numpy", "goal", "load")] + rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
