"""The paper's experiments as functions; ``paper-sim`` is the simulation of section 3.4.

``paper-sim``: the Staubli TX2-90L of Table 1 is the nominal model; the true arm has every length
+0.5 % and every angle +1.0° (:func:`armcal.simulate.simulate` with the ``"paper"`` protocol:
no noise, no non-geometric errors). 8,000 random joint configurations are split 6:1:1 into
train, validation and test (seeded). Calibrated on train (validation for early stopping):

* ``hybrid`` with ``prior="nominal"`` — the paper's setting: the networks learn the whole
  geometric deviation on top of the nominal model;
* ``lm`` — geometric identification alone;
* ``hybrid`` with the LM prior (armcal's default).

Reported on the test set: the reduction of the mean position and orientation error against the
uncalibrated nominal model, next to the paper's 94.48 % and 97.98 % (Figs. 7 and 8 show the
error distributions before and after).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armcal.errors import ArmcalError

__all__ = ["EXPERIMENTS", "PAPER_REDUCTION", "PAPER_SIM_ROBOT", "PaperSimResult", "paper_sim", "paper_sim_table"]

EXPERIMENTS = ("paper-sim",)
PAPER_SIM_ROBOT = "staubli_tx2_90l"
PAPER_REDUCTION = {"position": 94.48, "orientation": 97.98}
"""Section 3.4: reduction of the position and orientation error by the paper's method, %."""

_RUNS = (("nominal", "nominal", None), ("hybrid-nominal-prior", "hybrid", "nominal"), ("lm", "lm", None), ("hybrid-lm-prior", "hybrid", "lm"))


@dataclass
class PaperSimResult:
    """Test-set reports and reductions (%) of each run; ``errors`` holds the per-pose errors."""

    n: int
    seed: int
    split: dict
    rows: list[dict]
    errors: dict = field(default_factory=dict, repr=False)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {
            "experiment": "paper-sim",
            "robot": PAPER_SIM_ROBOT,
            "protocol": "paper: lengths +0.5 %, angles +1.0 deg, no noise",
            "n": self.n,
            "seed": self.seed,
            "split": self.split,
            "paper_reduction_percent": PAPER_REDUCTION,
            "rows": self.rows,
            "seconds": self.seconds,
        }


def paper_sim(*, n: int = 8000, seed: int = 0, out_dir=None, preset: str | None = None, params: dict | None = None, progress: bool = False) -> PaperSimResult:
    """Run the section 3.4 simulation; with ``out_dir`` write ``results.json`` and Figs. 7 and 8.

    Args:
        n: poses (the paper: 8,000), split 6:1:1.
        seed: seeds the simulation, the split and the networks.
        out_dir: output directory, or None to write nothing.
        preset, params: training preset and overrides of the hybrid runs.
        progress: a tqdm bar over the runs on stderr.
    """
    from tqdm import tqdm

    from armcal.calibrator import Calibrator
    from armcal.data.splits import calibration_split, experiment_split
    from armcal.geometry.metrics import orientation_errors, position_errors, reduction_percent, summarize
    from armcal.simulate import simulate

    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 16:
        raise ArmcalError(f"paper-sim needs at least 16 poses to split 6:1:1, found n={n!r}")
    t0 = time.perf_counter()
    meas, _truth = simulate(PAPER_SIM_ROBOT, "paper", int(n), seed=int(seed))
    train, val, test = experiment_split(meas, None, seed, fractions=(6 / 8, 1 / 8, 1 / 8))
    fit_data, val_fraction = calibration_split(train, val, seed)
    rows, errors = [], {}
    bar = tqdm(_RUNS, desc="paper-sim", unit="run", file=sys.stderr, disable=not progress, leave=False)
    for label, method, prior in bar:
        bar.set_postfix_str(label)
        kw = {"prior": prior, "preset": preset, "params": params, "val_fraction": val_fraction} if method == "hybrid" else {}
        cal = Calibrator(PAPER_SIM_ROBOT, method=method, seed=seed, **kw).fit(fit_data)
        P, R = cal.predict(test.q, test.session, test.target)
        ep, er = position_errors(test.position, P), orientation_errors(test.rotation, R)
        errors[label] = (ep, er)
        row = {"run": label, "method": method, "prior": prior, "position_mm": summarize(ep), "orientation_deg": summarize(er), "train_seconds": float(cal.fit_seconds_)}
        if method == "hybrid":
            row["kept"] = cal.kept_
        rows.append(row)
    bar.close()
    base = rows[0]
    for row in rows:
        row["reduction_percent"] = {
            "position": reduction_percent(base["position_mm"]["mean"], row["position_mm"]["mean"]),
            "orientation": reduction_percent(base["orientation_deg"]["mean"], row["orientation_deg"]["mean"]),
        }
    res = PaperSimResult(int(n), int(seed), {"train": train.n, "val": val.n, "test": test.n}, rows, errors, time.perf_counter() - t0)
    if out_dir is not None:
        _write(res, Path(out_dir))
    return res


def _write(res: PaperSimResult, out: Path) -> None:
    from armcal.experiments import figures
    from armcal._io import atomic_path

    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "results.json") as tmp:
        tmp.write_text(json.dumps(res.to_dict(), indent=1))
    (bp, br), (ap, ar) = res.errors["nominal"], res.errors["hybrid-nominal-prior"]
    labels = ("nominal (before)", "hybrid, nominal prior (after)")
    figures.error_distribution(bp, ap, unit="mm", title="Position error before and after calibration (paper simulation)", path=out / "position_before_after.png", labels=labels)
    figures.error_distribution(br, ar, unit="deg", title="Orientation error before and after calibration (paper simulation)", path=out / "orientation_before_after.png", labels=labels)


def paper_sim_table(res: PaperSimResult) -> str:
    """The printed table: mean errors and their reduction against the nominal model, with the paper's."""
    s = res.split
    head = f"{'run':<22}{'pos mean mm':>12}{'pos max mm':>12}{'ori mean deg':>13}{'ori max deg':>12}{'pos red. %':>11}{'ori red. %':>11}{'train s':>9}"
    lines = [f"paper simulation (section 3.4), {PAPER_SIM_ROBOT}, {res.n} poses (seed {res.seed}): {s['train']} train / {s['val']} validation / {s['test']} test", head, "-" * len(head)]
    for r in res.rows:
        p, o, red = r["position_mm"], r["orientation_deg"], r["reduction_percent"]
        lines.append(f"{r['run']:<22}{p['mean']:>12.4f}{p['max']:>12.4f}{o['mean']:>13.4f}{o['max']:>12.4f}{red['position']:>11.2f}{red['orientation']:>11.2f}{r['train_seconds']:>9.2f}")
    lines.append(f"{'paper (section 3.4)':<22}{'':>12}{'':>12}{'':>13}{'':>12}{PAPER_REDUCTION['position']:>11.2f}{PAPER_REDUCTION['orientation']:>11.2f}")
    return "\n".join(lines)
