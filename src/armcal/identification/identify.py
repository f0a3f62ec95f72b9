"""Geometric identification: base and tool frames and DH parameters by Levenberg–Marquardt.

:func:`identify` starts from closed-form frames (:mod:`.start`), then runs the LM loop
(:mod:`.lm`) on the campaign's identification problem (:mod:`.problem`: the paper's residual,
eq. 3–6, and its analytic base-frame Jacobian, eq. 5): first on the frames alone, then on
frames and kinematics, re-estimating the orientation weight ω and rejecting outliers on the way.
This module holds the settings, the identifiability choice, the outlier rule and the report.

Identifiability: the columns of the scaled Jacobian are taken in a fixed priority order (frames,
then joints base to flange); a column that adds less than ``identifiability_tol`` of a new direction
to those already chosen cannot be told apart from them by the data, so that parameter is held at its
current value and reported with the parameters it depends on (``d1`` with the base height, the last
link with the tool, ``d`` of a parallel link with its neighbour, the tool orientation in a
position-only campaign, …). The choice is re-checked at the solution. This is what keeps the
parallel-axis offsets physically sane (never the ±20,000 mm of the paper's Table 2).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.data.checks import check_enough_poses
from armcal.data.measurements import Measurements
from armcal.errors import ArmcalError, PoorFitError
from armcal.identification.consistency import check_consistency
from armcal.identification.lm import Status, levenberg_marquardt
from armcal.identification.problem import Param, Problem, layout
from armcal.identification.start import initial_bases, initial_frames
from armcal.model.geometric import GeometricModel
from armcal.model.joint_errors import JOINT_ERROR_KINDS, JointErrorModel
from armcal.model.robot import Frame, Robot

__all__ = [
    "IdentificationOptions",
    "IdentificationResult",
    "ParameterInfo",
    "Status",
    "identify",
    "initial_frames",
]

METHODS = ("nominal", "frames", "lm", "base")
OUTLIER_RULES = ("reject", "keep")
DEFAULT_ORIENTATION_WEIGHT = (0.02 / math.radians(0.01)) ** 2  # mm²/rad²: tracker σ_p / σ_r, squared
_AUTO_WEIGHT_BOUNDS = (1e2, 1e8)  # mm²/rad²: keeps one badly fitted component from ruling ω
_IDENTIFIABILITY_ROUNDS = 3  # re-check the free set at the solution, at most this often
_OUTLIER_ROUNDS = 2  # reject, refit, reject once more
# Residuals (position RMS mm, orientation RMS deg) beyond which a fit is refused. A full geometric
# fit (lm) of a real arm leaves ≤ 1 mm and ≈ 0.1° (Series C: 0.49 mm, 0.056°; the realistic
# virtual arms 0.15 mm, 0.02°): 10 mm or 2° is far beyond any arm and tracker. With the nominal
# kinematics kept (frames, base) a real arm leaves a few mm (Series C 1.0 mm, 0.08°; the realistic
# virtual arms 1–1.6 mm, 0.12°) and the paper's virtual arm, every DH angle 1° off, 31 mm and 3.8°:
# 100 mm or 10° is beyond any arm. Mixed-up units or conventions leave tens of degrees.
_POOR_FIT_BOUNDS = {"lm": (10.0, 2.0), "frames": (100.0, 10.0), "base": (100.0, 10.0)}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class IdentificationOptions:
    """Settings of :func:`identify`; validated on construction, :meth:`from_dict` rejects unknown keys.

    Attributes:
        orientation_weight: ω in mm²/rad², or ``"auto"`` (variance-component estimate from the
            residuals, bounded to [1e2, 1e8]).
        parallel_tol_deg: links whose twist is within this of 0°/180° get Hayati's beta (deg).
        identifiability_tol: minimum new-direction share of a scaled Jacobian column, in (0, 1).
        max_iterations, ftol, xtol: LM stopping rules (most iterations per run, relative cost
            change, scaled step).
        outliers: ``"reject"`` poses whose residual is beyond ``outlier_sigma`` robust sigmas
            (reported, refitted without them), or ``"keep"``.
        outlier_sigma: the threshold in robust (MAD) standard deviations.
        joint_errors: also identify non-geometric joint errors with ``lm`` — ``"none"``,
            ``"harmonics"`` (gear errors), ``"gravity"`` (compliance) or ``"all"``; see
            :mod:`armcal.model.joint_errors`.
        check_consistency: before any fit, refuse data that do not fit the robot whatever the
            base and tool (wrong units, quaternion order, Euler sequence; see
            :mod:`armcal.identification.consistency`).
        accept_poor_fit: keep a fit that stopped at ``max_iterations`` or left residuals beyond
            what an arm and tracker give (see ``_POOR_FIT_BOUNDS``); refused by default.
    """

    orientation_weight: float | str = "auto"
    parallel_tol_deg: float = 5.0  # a few degrees: a nominal 0° twist, machined with a small error
    identifiability_tol: float = 1e-3  # 0.1 % of a new direction: well above rounding, below real effects
    max_iterations: int = 100
    ftol: float = 1e-12  # stop when the cost stops moving at double-precision level
    xtol: float = 1e-12
    outliers: str = "reject"
    outlier_sigma: float = 8.0  # far out: a bad tracker reading, not the tail of the noise
    joint_errors: str = "none"
    check_consistency: bool = True
    accept_poor_fit: bool = False

    def __post_init__(self):
        w = self.orientation_weight
        if not (w == "auto" or (_is_number(w) and w > 0)):
            raise ArmcalError(f"orientation_weight must be 'auto' or a positive number (mm²/rad²), found {w!r}")
        if not _is_number(self.parallel_tol_deg) or not 0 <= self.parallel_tol_deg < 90:
            raise ArmcalError(f"parallel_tol_deg must be an angle in [0, 90) deg, found {self.parallel_tol_deg!r}")
        if not _is_number(self.identifiability_tol) or not 0 < self.identifiability_tol < 1:
            raise ArmcalError(f"identifiability_tol must be a share in (0, 1), found {self.identifiability_tol!r}")
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise ArmcalError(f"max_iterations must be a positive integer, found {self.max_iterations!r}")
        for name in ("ftol", "xtol"):
            v = getattr(self, name)
            if not _is_number(v) or v < 0:
                raise ArmcalError(f"{name} must be a number >= 0, found {v!r}")
        if self.outliers not in OUTLIER_RULES:
            raise ArmcalError(f"outliers must be 'reject' or 'keep', found {self.outliers!r}")
        if not _is_number(self.outlier_sigma) or self.outlier_sigma <= 0:
            raise ArmcalError(f"outlier_sigma must be a positive number of robust sigmas, found {self.outlier_sigma!r}")
        if self.joint_errors not in JOINT_ERROR_KINDS:
            raise ArmcalError(f"joint_errors must be one of {', '.join(JOINT_ERROR_KINDS)}, found {self.joint_errors!r}")
        for name in ("check_consistency", "accept_poor_fit"):
            if not isinstance(getattr(self, name), bool):
                raise ArmcalError(f"{name} must be true or false, found {getattr(self, name)!r}")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Names of all options."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: dict | None) -> "IdentificationOptions":
        """Options from a dict (e.g. JSON; None gives the defaults).

        Raises:
            ArmcalError: for unknown keys (the message names them and the valid keys) or bad values.
        """
        if d is not None and not isinstance(d, dict):
            raise ArmcalError(f"identification options: expected a mapping of option → value, found {type(d).__name__}")
        d = dict(d or {})
        bad = sorted(set(d) - set(cls.keys()))
        if bad:
            raise ArmcalError(f"unknown identification option(s) {', '.join(map(str, bad))}; valid: {', '.join(sorted(cls.keys()))}")
        return cls(**d)

    def to_dict(self) -> dict:
        """JSON-safe dict; ``IdentificationOptions.from_dict(o.to_dict()) == o``."""
        return asdict(self)


@dataclass
class ParameterInfo:
    """One model parameter: value and standard deviation in ``unit``; status ``identified`` or ``fixed``."""

    name: str
    group: str  # "kinematics", "base", "tool", "joint"
    unit: str
    nominal: float
    value: float
    std: float | None
    status: str
    reason: str = ""


@dataclass
class IdentificationResult:
    model: GeometricModel
    method: str
    status: Status
    parameters: list[ParameterInfo]
    n_poses: int
    n_residuals: int
    n_identified: int
    rank: int
    n_candidates: int
    condition_number: float
    orientation_weight: float | None
    iterations: int
    cost_history: list[float]
    outliers: list[int] = field(default_factory=list)
    seconds: float = 0.0
    rms_position_mm: float = float("nan")
    rms_orientation_deg: float | None = None

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "model"}
        d["status"] = self.status.value
        return d

    def summary(self) -> str:
        """Human-readable identifiability and parameter report."""
        lines = [
            f"{self.method}: {self.status.value} after {self.iterations} iterations, {self.seconds:.2f} s; "
            f"{self.n_identified} parameters identified from {self.n_poses} poses "
            f"(rank {self.rank} of {self.n_candidates} candidates, condition number {self.condition_number:.3g})",
        ]
        if self.outliers:
            lines.append(f"outliers rejected: {len(self.outliers)} poses (rows {', '.join(str(i + 1) for i in self.outliers[:20])}{' …' if len(self.outliers) > 20 else ''} of the identified data, from 1)")
        fixed = [p for p in self.parameters if p.status == "fixed" and p.reason and not p.reason.startswith("not fitted")]
        if self.method in ("frames", "base"):
            lines.append("kinematics held at the robot file's values" + (" (and the tools)" if self.method == "base" else ""))
        if fixed:
            lines.append("not identifiable from these data (held fixed):")
            lines += [f"  {p.name}: {p.reason}" for p in fixed]
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Identifiability


def _select(J: np.ndarray, candidates: list[int], names: list[str], tol: float) -> tuple[list[int], dict[int, str]]:
    """Greedy Gram–Schmidt over unit-scaled columns in priority order."""
    chosen: list[int] = []
    reasons: dict[int, str] = {}
    basis = np.zeros((J.shape[0], 0))
    norms = np.linalg.norm(J, axis=0)
    floor = 1e-9 * float(norms.max()) if norms.size else 0.0  # rounding noise is no effect
    for j in candidates:
        if norms[j] <= floor:
            reasons[j] = "no effect on the measured quantities"
            continue
        c = J[:, j] / norms[j]
        r = c - basis @ (basis.T @ c)
        r = r - basis @ (basis.T @ r)
        share = float(np.linalg.norm(r))
        if share < tol:
            if chosen:
                Jc = J[:, chosen] / norms[chosen]
                coef = np.linalg.solve(Jc.T @ Jc + 1e-12 * np.eye(len(chosen)), Jc.T @ c)
                top = np.argsort(-np.abs(coef))[:2]
                reasons[j] = "cannot be told apart from " + " and ".join(names[chosen[k]] for k in top if abs(coef[k]) > 1e-3)
            else:
                reasons[j] = "no effect on the measured quantities"
            continue
        chosen.append(j)
        basis = np.concatenate([basis, (r / share)[:, None]], axis=1)
    return chosen, reasons


def _candidates(params: list[Param], method: str) -> list[int]:
    """The parameters ``method`` may fit, in priority order."""
    if method == "frames":
        return [j for j, p in enumerate(params) if p.group in ("base", "tool")]
    if method == "base":
        return [j for j, p in enumerate(params) if p.group == "base"]
    return list(range(len(params)))


# ----------------------------------------------------------------------------------------------
# The fit


@dataclass
class _Fit:
    """One identification run: its problem, what is free, and the record of every LM run so far."""

    meas: Measurements
    problem: Problem
    opts: IdentificationOptions
    method: str
    free: list[int] = field(default_factory=list)
    reasons: dict[int, str] = field(default_factory=dict)
    status: Status = Status.CONVERGED
    iterations: int = 0
    history: list[float] = field(default_factory=list)
    outliers: list[int] = field(default_factory=list)

    @property
    def auto_weight(self) -> bool:
        return self.opts.orientation_weight == "auto" and self.problem.R is not None

    def choose(self, method: str) -> list[int]:
        """Pick the identifiable parameters among ``method``'s candidates at the current state."""
        _, J = self.problem.jacobian()
        names = [p.name for p in self.problem.params]
        free, self.reasons = _select(J.numpy(), _candidates(self.problem.params, method), names, self.opts.identifiability_tol)
        return free

    def solve(self) -> None:
        """Run LM on the free parameters, after checking that the poses in use are enough."""
        mask = self.problem.mask.numpy()
        check_enough_poses(self.meas if mask.all() else self.meas.subset(mask), len(self.free), f"the '{self.method}' identification")
        run = levenberg_marquardt(self.problem, self.free, max_iterations=self.opts.max_iterations, ftol=self.opts.ftol, xtol=self.opts.xtol)
        if not self.history:
            self.history.append(run.initial_cost)
        self.history += run.costs
        self.status = run.status
        self.iterations += run.iterations

    def reweigh(self, omega: float) -> None:
        """Set ω (mm²/rad²) and refit."""
        self.problem.omega = omega
        self.history.append(self.problem.cost())
        self.solve()

    def fit_frames(self) -> None:
        """Frames (or bases) only, from the closed-form start; then ω from those residuals."""
        self.free = self.choose("base" if self.method == "base" else "frames")
        self.solve()
        if self.auto_weight:
            self.reweigh(_auto_omega(self.problem))

    def fit_kinematics(self) -> None:
        """Frames and kinematics, re-choosing the free set at the solution until it holds."""
        for k in range(_IDENTIFIABILITY_ROUNDS):
            free = self.choose(self.method)
            if k > 0 and free == self.free:
                break
            self.free = free
            self.solve()
            if self.auto_weight:
                w = _auto_omega(self.problem)
                if not (0.5 < w / self.problem.omega < 2.0):
                    self.reweigh(w)

    def reject_outliers(self) -> None:
        """Mask the poses beyond ``outlier_sigma`` robust sigmas and refit, twice at most."""
        for _ in range(_OUTLIER_ROUNDS):
            new = _find_outliers(self.problem, self.opts.outlier_sigma)
            if not new:
                break
            self.outliers += new
            self.problem.mask[torch.as_tensor(new)] = False
            self.solve()


def _auto_omega(problem: Problem) -> float | None:
    """Variance-component estimate of ω (mm²/rad²): mean squared position over mean squared
    orientation residual, at the current state."""
    if problem.R is None:
        return None
    saved = problem.omega
    problem.omega = 1.0
    with torch.no_grad():
        r = problem.residual(problem.zero()).reshape(-1, 6)
    problem.omega = saved
    sp = float((r[:, :3] ** 2).mean())
    sr = float((r[:, 3:] ** 2).mean())
    if sr <= 0 or sp <= 0:
        return DEFAULT_ORIENTATION_WEIGHT
    return float(np.clip(sp / sr, *_AUTO_WEIGHT_BOUNDS))


def _find_outliers(problem: Problem, sigma: float) -> list[int]:
    """Rows (of the whole campaign) in use whose residual norm is beyond ``sigma`` robust sigmas."""
    with torch.no_grad():
        r = problem.residual(problem.zero())
    e = torch.linalg.vector_norm(r.reshape(-1, 6 if problem.with_orientation else 3), dim=-1).numpy()
    med = np.median(e)
    mad = 1.4826 * np.median(np.abs(e - med))
    if mad <= 0:
        return []
    bad = np.flatnonzero(e > med + sigma * mad)
    rows = np.flatnonzero(problem.mask.numpy())
    return [int(i) for i in rows[bad]]


def identify(
    meas: Measurements,
    start: Robot | GeometricModel,
    method: str = "lm",
    options: IdentificationOptions | dict | None = None,
) -> IdentificationResult:
    """Identify a geometric model from a campaign.

    Args:
        meas: the campaign (tracker frame; sessions and targets as labelled).
        start: the nominal robot, or a model to start from (e.g. for ``method="base"``).
        method: ``"nominal"`` (nothing fitted: the robot file as it stands), ``"frames"`` (base and
            tool only), ``"lm"`` (frames and kinematics) or ``"base"`` (base frames only, the
            rest of ``start`` kept: a new tracker placement).
        options: :class:`IdentificationOptions` or a dict of them.
    Returns:
        :class:`IdentificationResult` with the model, parameter table (value, std), identifiability
        report and convergence history.
    """
    # LM works on many small tensors: one thread is faster than two and immune to a busy CPU.
    with limit_threads(1, blas=True):
        return _identify(meas, start, method, options)


def _start_model(meas: Measurements, start: Robot | GeometricModel, method: str, opts: IdentificationOptions) -> GeometricModel:
    """The model LM starts from: ``start`` (bases reset per session for ``"base"``) or the
    nominal robot, with closed-form frames, and a joint-error model if asked for."""
    if isinstance(start, GeometricModel):
        model = start.copy()
        if method == "base":
            model.bases = {s: next(iter(start.bases.values())).copy() for s in meas.sessions}
    else:
        model = GeometricModel.nominal(start, meas.sessions, meas.targets)
    if method == "lm" and opts.joint_errors != "none" and model.joints is None:
        model.joints = JointErrorModel.for_kind(opts.joint_errors, model.robot)
    if method == "nominal":
        return model
    return initial_bases(model, meas) if method == "base" else initial_frames(model, meas)


def _identify(meas, start, method, options) -> IdentificationResult:
    opts = options if isinstance(options, IdentificationOptions) else IdentificationOptions.from_dict(options)
    if method not in METHODS:
        raise ArmcalError(f"unknown identification method {method!r}: expected nominal, frames, lm or base")
    t0 = time.perf_counter()
    robot = start.robot if isinstance(start, GeometricModel) else start
    if opts.check_consistency:
        check_consistency(meas, robot)
    nominal_dh = robot.dh_table().numpy()
    model = _start_model(meas, start, method, opts)
    parallel = set(model.robot.parallel_links(opts.parallel_tol_deg))
    params = layout(model.robot, list(model.bases), list(model.tools), parallel, model.joints if method == "lm" else None)
    if method == "nominal":
        fit = _Fit(meas, Problem(meas, model, params, None), opts, method)
        fit.history = [fit.problem.cost()]
        return _report(fit, nominal_dh=nominal_dh, seconds=time.perf_counter() - t0, J=None)
    omega = None if meas.rotation is None else (DEFAULT_ORIENTATION_WEIGHT if opts.orientation_weight == "auto" else float(opts.orientation_weight))
    fit = _Fit(meas, Problem(meas, model, params, omega), opts, method)
    fit.fit_frames()
    if method == "lm":
        fit.fit_kinematics()
    if opts.outliers == "reject":
        fit.reject_outliers()
    _, J = fit.problem.jacobian()
    result = _report(fit, nominal_dh=nominal_dh, seconds=time.perf_counter() - t0, J=J.numpy())
    if not opts.accept_poor_fit:
        _refuse_poor_fit(result, meas.source)
    return result


def _refuse_poor_fit(res: IdentificationResult, source: str) -> None:
    """Raise :class:`PoorFitError` for a fit that stopped at the iteration limit with its cost
    still falling, or whose RMS residual is beyond ``_POOR_FIT_BOUNDS``. A stall (no step lowers
    the cost) is a minimum reached to rounding, and a settled run (the iteration limit, the cost
    settled: :data:`armcal.identification.lm.SETTLED_REL`) a minimum to measurement precision:
    neither is a failure."""
    max_mm, max_deg = _POOR_FIT_BOUNDS[res.method]
    rms = f"position RMS {res.rms_position_mm:.3g} mm" + ("" if res.rms_orientation_deg is None else f", orientation RMS {res.rms_orientation_deg:.3g}°")
    bad_r = res.rms_orientation_deg is not None and res.rms_orientation_deg > max_deg
    if res.status is Status.MAX_ITERATIONS:
        found = f"stopped after {res.iterations} iterations without converging ({rms})"
        causes = "data that do not belong to this robot (units, joint order or zeros, orientation convention) or many bad readings"
    elif res.rms_position_mm > max_mm or bad_r:
        found = f"leaves {rms}, beyond the {max_mm:g} mm and {max_deg:g}° that an arm and a tracker stay within"
        causes = ("an orientation convention mix-up (quaternion order, Euler sequence, inverted rotations)" if bad_r and res.rms_position_mm <= max_mm
                  else "wrong units, joint order or zeros, another robot, or many bad readings")
    else:
        return
    raise PoorFitError(f"{source}: the '{res.method}' identification {found}; likely causes: {causes}; "
                       "no model kept (--accept-poor-fit keeps it anyway)")


# ----------------------------------------------------------------------------------------------
# The report


def _statistics(J: np.ndarray | None, free: list[int], r: np.ndarray) -> tuple[int, float, dict[int, float]]:
    """(rank of the scaled Jacobian, condition number over the free columns, std of each free
    parameter in its internal unit: mm or rad) from the residual ``r`` and Jacobian ``J``."""
    if J is None or not free:
        return 0, float("nan"), {}
    Jf = J[:, free]
    norms = np.linalg.norm(J, axis=0)
    norms[norms == 0] = 1.0
    s_all = np.linalg.svd(J / norms, compute_uv=False)
    rank = int((s_all > 1e-8 * s_all[0]).sum()) if s_all.size else 0
    nf = np.linalg.norm(Jf, axis=0)
    nf[nf == 0] = 1.0
    s_free = np.linalg.svd(Jf / nf, compute_uv=False)
    cond = float(s_free[0] / s_free[-1]) if s_free[-1] > 0 else float("inf")
    sigma2 = float(r @ r) / max(len(r) - len(free), 1)
    stds = {}
    try:
        cov = np.linalg.pinv(Jf.T @ Jf) * sigma2
        stds = {j: math.sqrt(max(cov[k, k], 0.0)) for k, j in enumerate(free)}
    except np.linalg.LinAlgError:
        pass
    return rank, cond, stds


def _frame_component(model: GeometricModel, p: Param) -> tuple[float, float]:
    """Frame parameters are reported as xyz (mm) and fixed-axis rpy (deg) of the identified frame."""
    T = model.bases[p.key] if p.group == "base" else model.tools[p.key]
    fr = Frame.from_matrix(T)
    return float("nan"), float((fr.xyz + fr.rpy)[p.col])


def _parameter_table(fit: _Fit, nominal_dh: np.ndarray, stds: dict[int, float]) -> list[ParameterInfo]:
    model, free = fit.problem.model, set(fit.free)
    dh = model.robot.dh_table().numpy()
    infos = []
    for j, p in enumerate(fit.problem.params):
        scale = 180.0 / math.pi if p.unit == "deg" else 1.0
        if p.group == "kinematics":
            nominal, value = nominal_dh[p.key, p.col] * scale, dh[p.key, p.col] * scale
        elif p.group == "joint":
            nominal, value = 0.0, float(model.joints.coefficients[p.key])
        else:
            nominal, value = _frame_component(model, p)
        std = stds.get(j)
        reason = "" if j in free else fit.reasons.get(j, "" if fit.method == "lm" else f"not fitted by '{fit.method}'")
        infos.append(
            ParameterInfo(
                name=p.name, group=p.group, unit=p.unit, nominal=float(nominal), value=float(value),
                std=None if std is None else float(std * scale), status="identified" if j in free else "fixed", reason=reason,
            )
        )
    return infos


def _report(fit: _Fit, *, nominal_dh: np.ndarray, seconds: float, J: np.ndarray | None) -> IdentificationResult:
    """The result of ``fit`` at its final state; ``J`` the Jacobian there (None: no statistics)."""
    problem = fit.problem
    with torch.no_grad():
        r = problem.residual(problem.zero()).numpy()
    rank, cond, stds = _statistics(J, fit.free, r)
    e = r.reshape(-1, 6 if problem.with_orientation else 3)
    if problem.weights is not None:  # the RMS in mm of the rows as measured, not as weighted
        e = e.copy()
        e[:, :3] /= problem.weights[problem.mask].numpy()[:, None]
    rms_r = None
    if problem.with_orientation:
        rms_r = float(np.degrees(np.sqrt((e[:, 3:] ** 2).sum(-1).mean()) / math.sqrt(problem.omega)))
    return IdentificationResult(
        model=problem.model,
        method=fit.method,
        status=fit.status,
        parameters=_parameter_table(fit, nominal_dh, stds),
        n_poses=int(problem.mask.sum()),
        n_residuals=len(r),
        n_identified=len(fit.free),
        rank=rank,
        n_candidates=len(problem.params),
        condition_number=cond,
        orientation_weight=problem.omega,
        iterations=fit.iterations,
        cost_history=[float(c) for c in fit.history],
        outliers=sorted(fit.outliers),
        seconds=seconds,
        rms_position_mm=float(np.sqrt((e[:, :3] ** 2).sum(-1).mean())),
        rms_orientation_deg=rms_r,
    )
