"""The result of a compensation, one row per desired pose, and its output file."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from armcal.compensate.settings import STATUSES, Status
from armcal.data.tables import write_table
from armcal.errors import DataError

__all__ = ["CompensationResult", "write_compensation"]


@dataclass
class CompensationResult:
    """Compensated joints, one row per desired pose.

    Attributes:
        q: (N, 6) joints (rad) at which the model predicts the desired pose; for refused rows the
            last iterate (NaN where there was no start at all).
        q_start: (N, 6) the start joints (given, program, or geometric IK — where the skeleton
            does not reach the pose, its nearest approach; NaN where none).
        status: (N,) one of :data:`STATUSES` (the values of :class:`Status`).
        reason: (N,) why a row was refused ("" for ``ok``).
        residual_mm: (N,) the solver's position residual ``‖P* − P(q)‖`` (mm) by the model's own
            prediction: how well the equations were solved (~1e-9), not the arm's accuracy
            (output column ``solver_residual_mm``; the accuracy is ``pos_r95_mm``).
        residual_deg: (N,) the solver's orientation residual (deg; NaN for position-only rows;
            column ``solver_residual_deg``).
        iterations: (N,) LM iterations.
        desired_base: (N, 4, 4) desired ``T_base_target`` (mm); for position-only rows the
            rotation part is NaN.
        session, target: (N,) labels of each row.
        configuration: (N,) the arm configuration of ``q`` (e.g. ``"righty,epositive,wpositive"``,
            :mod:`armcal.model.configuration`; ``""`` where the robot has no family or no joints).
        orientation_source: (N,) where the orientation came from: ``"target"`` (given);
            for position-only rows, whose minimum-norm steps keep the start's orientation but for
            what the position correction needs, ``"start"`` (their start joints) or
            ``"nominal_ik"`` (no start joints: the geometric IK's position solution in the
            requested configuration, solved from the home pose first, nearest to home).
        pos_r95_mm: (N,) the model's 95 % position uncertainty radius at ``q`` (mm) where the
            calibrator offers one (``pose_uncertainty``), else None.
        seconds: wall time of the solve.
        info: solver settings and counters (e.g. rows that used the model's Jacobian).
    """

    q: np.ndarray
    q_start: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    residual_mm: np.ndarray
    residual_deg: np.ndarray
    iterations: np.ndarray
    desired_base: np.ndarray
    session: np.ndarray
    target: np.ndarray
    configuration: np.ndarray | None = None
    orientation_source: np.ndarray | None = None
    pos_r95_mm: np.ndarray | None = None
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.status)

    @property
    def ok(self) -> np.ndarray:
        """(N,) rows whose compensated joints met the target."""
        return self.status == Status.OK.value

    def counts(self) -> dict[str, int]:
        """Rows per status (every status of :data:`STATUSES`, zeros included)."""
        return {s: int(np.sum(self.status == s)) for s in STATUSES}

    def summary(self) -> dict:
        """``{"n", "ok", "refused": {status: count}, "worst_mm", "worst_deg", "seconds"}``; the
        worst residuals are over the ``ok`` rows (NaN when there are none)."""
        ok = self.ok
        c = self.counts()
        rd = self.residual_deg[ok]
        rd = rd[np.isfinite(rd)]
        return {
            "n": len(self),
            "ok": c["ok"],
            "refused": {k: v for k, v in c.items() if k != "ok" and v},
            "worst_mm": float(np.max(self.residual_mm[ok])) if ok.any() else float("nan"),
            "worst_deg": float(np.max(rd)) if rd.size else float("nan"),
            "seconds": float(self.seconds),
        }

    def summary_line(self) -> str:
        """One line: how many met, refused by reason, worst residual."""
        s = self.summary()
        refused = ", ".join(f"{k} {v}" for k, v in s["refused"].items()) or "none"
        worst = f"{s['worst_mm']:.3g} mm" + ("" if math.isnan(s["worst_deg"]) else f", {s['worst_deg']:.3g} deg")
        return f"compensated {s['ok']} of {s['n']} targets; refused: {refused}; worst residual {worst if s['ok'] else '-'}; {s['seconds']:.3f} s"

    def to_frame(self, extra: pd.DataFrame | None = None, prismatic=None) -> pd.DataFrame:
        """The result as a table, the layout of :func:`write_compensation`.

        Columns: the ``extra`` columns first (e.g. the input's ids; those named like a result
        column are left out), then ``q1…q6`` in **degrees** (NaN for refused rows, so a refused
        row can never be played by mistake), ``status``, ``reason``, ``solver_residual_mm``,
        ``solver_residual_deg`` (how well the model's equations were solved, NaN for
        position-only rows — not an accuracy), ``pos_r95_mm`` (only where the model gives one),
        ``configuration``, ``orientation_source``, ``session`` and ``target``.
        """
        q = np.degrees(self.q)
        if prismatic is not None:  # a prismatic joint is written in mm, as it is read
            q = np.where(np.asarray(prismatic, dtype=bool)[None, :], self.q, q)
        q = np.where(self.ok[:, None], q, np.nan)
        cols = {f"q{i + 1}": q[:, i] for i in range(q.shape[1])}
        cols.update(
            {
                "status": np.asarray(self.status, dtype=object),
                "reason": np.asarray(self.reason, dtype=object),
                "solver_residual_mm": self.residual_mm,
                "solver_residual_deg": self.residual_deg,
            }
        )
        if self.pos_r95_mm is not None:
            cols["pos_r95_mm"] = np.where(self.ok, self.pos_r95_mm, np.nan)
        n = len(self)
        cols.update(
            {
                "configuration": np.asarray(self.configuration if self.configuration is not None else [""] * n, dtype=object),
                "orientation_source": np.asarray(self.orientation_source if self.orientation_source is not None else [""] * n, dtype=object),
                "session": np.asarray(self.session, dtype=object),
                "target": np.asarray(self.target, dtype=object),
            }
        )
        df = pd.DataFrame(cols)
        if extra is None or not len(extra.columns):
            return df
        if len(extra) != len(df):
            raise DataError(f"extra columns have {len(extra)} rows but there are {len(df)} compensated rows")
        keep = extra[[c for c in extra.columns if c not in cols]].reset_index(drop=True)
        return pd.concat([keep, df], axis=1)


def write_compensation(result: CompensationResult, path, extra=None, prismatic=None) -> None:
    """Write the compensated joints atomically (CSV or Parquet by extension): the table of
    :meth:`CompensationResult.to_frame` (``extra`` columns first, ``q1…qN`` in degrees — mm for
    the ``prismatic`` joints — empty for refused rows, then status, reason, residuals, session
    and target)."""
    write_table(result.to_frame(extra, prismatic), path)
