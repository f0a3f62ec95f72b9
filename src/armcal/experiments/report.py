"""A calibration report: one self-contained HTML page (figures embedded as base64 PNG) and its PNGs.

:func:`build_report` evaluates a model directory on a measurement campaign and writes
``OUT/report.html`` with

* the data: poses, sessions, targets, orientation or not, joint ranges (deg);
* the identification: every identified parameter with its standard deviation, and what the data
  could not identify (held fixed, with the reason), the condition number;
* the errors **before** — the nominal kinematics with only the base and tool frames registered
  on the data (a ``frames`` fit; the honest "uncalibrated" figure on tracker data) — and
  **after** — the model (and, for network models, its skeleton alone); position in mm,
  orientation in deg (eq. 8, 9);
* the error distributions before / after, the training curves of network models;
* the ten worst poses (position error), with their errors and joints (deg).

The page loads nothing from outside: no scripts, fonts or styles by URL. A tiny inline script
writes each image's ``naturalWidth`` into its ``data-natural-width`` attribute (and the number of
decoded images into ``body[data-images-decoded]``), so a headless browser's DOM dump shows that
the images decoded.
"""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path

import numpy as np

from armcal.errors import ArmcalError
from armcal.data.measurements import Measurements

__all__ = ["nominal_from_identification", "data_summary", "worst_poses", "build_report", "render_html"]

_STATS = ("mean", "rmse", "max", "std", "p95")
_KIN_COLUMNS = {"a": 0, "alpha": 1, "d": 2, "theta": 3, "beta": 4}
_KIN_NAME = re.compile(r"(a|alpha|d|theta|beta)(\d+)")

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}
figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
.note{color:#555;font-size:.9em}
"""

_SCRIPT = """
function armcalMarkImages(){var imgs=document.images,ok=0;for(var i=0;i<imgs.length;i++){var im=imgs[i];
im.setAttribute('data-natural-width',String(im.naturalWidth));if(im.complete&&im.naturalWidth>0){ok++;}}
document.body.setAttribute('data-images-decoded',String(ok));}
window.addEventListener('load',armcalMarkImages);
"""


# --------------------------------------------------------------------------- pure pieces


def nominal_from_identification(robot, identification: dict | None):
    """The robot before identification: ``robot`` with each kinematic parameter of the
    identification report (``a1``, ``alpha2``, ``beta3`` …, mm / deg) set back to its nominal
    value. Returns ``robot`` unchanged when the report has no kinematic parameters."""
    params = (identification or {}).get("parameters") or []
    kin = [p for p in params if p.get("group") == "kinematics"]
    if not kin:
        return robot
    dh = robot.dh_table().numpy().copy()
    for p in kin:
        m = _KIN_NAME.fullmatch(str(p["name"]))
        if m is None or not 1 <= int(m.group(2)) <= len(dh):
            continue
        v = float(p["nominal"])
        dh[int(m.group(2)) - 1, _KIN_COLUMNS[m.group(1)]] = math.radians(v) if p.get("unit") == "deg" else v
    return robot.with_dh_table(dh)


def data_summary(data: Measurements) -> dict:
    """Poses, sessions and targets (with counts), orientation, joint ranges (deg) of a campaign."""
    q = np.degrees(data.q)
    sessions, s_counts = np.unique(data.session.astype(str), return_counts=True)
    targets, t_counts = np.unique(data.target.astype(str), return_counts=True)
    return {
        "n": int(data.n),
        "source": str(data.source),
        "orientation": bool(data.has_orientation),
        "sessions": {str(k): int(v) for k, v in zip(sessions, s_counts)},
        "targets": {str(k): int(v) for k, v in zip(targets, t_counts)},
        "joint_range_deg": [[float(q[:, j].min()), float(q[:, j].max())] for j in range(q.shape[1])],
    }


def worst_poses(data: Measurements, position_errors, orientation_errors=None, k: int = 10) -> list[dict]:
    """The ``k`` poses with the largest position error: 1-based data row, session, target,
    position error (mm), orientation error (deg or None), joints (deg); largest first."""
    ep = np.asarray(position_errors, dtype=np.float64)
    order = np.argsort(-ep, kind="stable")[: int(k)]
    q = np.degrees(data.q)
    out = []
    for i in order:
        out.append(
            {
                "row": int(i) + 1,
                "session": str(data.session[i]),
                "target": str(data.target[i]),
                "position_mm": float(ep[i]),
                "orientation_deg": None if orientation_errors is None else float(orientation_errors[i]),
                "q_deg": [float(x) for x in q[i]],
            }
        )
    return out


# --------------------------------------------------------------------------- HTML


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(x, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}f}"


def _sig(x) -> str:
    """Six significant digits (parameters span mm, deg and tiny joint-error coefficients)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.6g}"


def _table(header: list[str], rows: list[list], cls: str = "", left: int = 1) -> str:
    th = "".join(f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>" for i, h in enumerate(header))
    body = []
    for r in rows:
        tds = "".join(f'<td class="l">{_e(c)}</td>' if i < left else f"<td>{_e(c)}</td>" for i, c in enumerate(r))
        body.append(f"<tr>{tds}</tr>")
    return f'<table class="{_e(cls)}"><thead><tr>{th}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _img(path: Path, alt: str) -> str:
    b64 = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<figure><img alt="{_e(alt)}" data-file="{_e(Path(path).name)}" src="data:image/png;base64,{b64}"><figcaption class="note">{_e(alt)}</figcaption></figure>'


def render_html(doc: dict, images: list[tuple[Path, str]]) -> str:
    """The report page of :func:`build_report`'s ``doc`` with ``images`` ((png path, caption)) embedded."""
    s = doc["data"]
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{_e(doc['title'])}</title>",
        f"<style>{_CSS}</style>",
        f"<script>{_SCRIPT}</script>",
        "</head><body>",
        f"<h1>{_e(doc['title'])}</h1>",
        f'<p class="note">model <code>{_e(doc["model"])}</code> ({_e(doc["method"])}), robot {_e(doc["robot"])}; data <code>{_e(s["source"])}</code>. Lengths mm, angles deg.</p>',
        '<h2 id="data">Data</h2>',
        _table(
            ["item", "value"],
            [
                ["poses", s["n"]],
                ["sessions", ", ".join(f"{k} ({v})" for k, v in s["sessions"].items())],
                ["targets", ", ".join(f"{k} ({v})" for k, v in s["targets"].items())],
                ["orientation", "yes" if s["orientation"] else "no (position only)"],
            ],
            "summary",
            left=2,
        ),
        _table(["joint", "min deg", "max deg"], [[f"q{j + 1}", _num(lo, 2), _num(hi, 2)] for j, (lo, hi) in enumerate(s["joint_range_deg"])], "joints"),
    ]
    ident = doc.get("identification")
    out.append('<h2 id="parameters">Identified parameters</h2>')
    if not ident:
        out.append(f'<p class="note">This model ({_e(doc["method"])}) has no identification report.</p>')
    else:
        out.append(
            f'<p class="note">{_e(ident.get("method"))}: {_e(ident.get("status"))}, {_e(ident.get("n_identified"))} parameters identified from {_e(ident.get("n_poses"))} poses; '
            f'rank {_e(ident.get("rank"))} of {_e(ident.get("n_candidates"))} candidates, condition number {_e(_num(ident.get("condition_number"), 3) if isinstance(ident.get("condition_number"), (int, float)) else ident.get("condition_number"))}.</p>'
        )
        rows = [
            [p["name"], p["group"], p["unit"], _sig(p["nominal"]), _sig(p["value"]), _sig(p["value"] - p["nominal"]), _sig(p.get("std"))]
            for p in ident.get("parameters", [])
            if p.get("status") == "identified"
        ]
        out.append(_table(["parameter", "group", "unit", "nominal", "identified", "change", "std"], rows, "parameters", left=3))
        fixed = [[p["name"], p["group"], p.get("reason", "")] for p in ident.get("parameters", []) if p.get("status") != "identified" and p.get("reason") and not str(p.get("reason")).startswith("not fitted")]
        out.append("<h3>Not identifiable from these data (held fixed)</h3>")
        out.append(_table(["parameter", "group", "reason"], fixed, "fixed", left=3) if fixed else '<p class="note">none: every candidate parameter was identified.</p>')
    out.append('<h2 id="errors">Errors before and after calibration</h2>')
    out.append(f'<p class="note">{_e(doc["before_note"])}</p>')
    err_rows = []
    for r in doc["errors"]:
        p, o = r["position_mm"], r["orientation_deg"] or {}
        err_rows.append([r["label"], r["n"], *[_num(p[k]) for k in _STATS], *[_num(o.get(k)) for k in _STATS]])
    head = ["model", "n", *[f"pos {k} mm" for k in _STATS], *[f"ori {k} deg" for k in _STATS]]
    out.append(_table(head, err_rows, "errors"))
    out.append('<h2 id="figures">Figures</h2>')
    out += [_img(p, cap) for p, cap in images]
    out.append('<h2 id="worst">Worst poses (position error)</h2>')
    wrows = [[w["row"], w["session"], w["target"], _num(w["position_mm"]), _num(w["orientation_deg"]), *[_num(x, 3) for x in w["q_deg"]]] for w in doc["worst"]]
    out.append(_table(["row", "session", "target", "pos mm", "ori deg", *[f"q{j + 1} deg" for j in range(len(s["joint_range_deg"]))]], wrows, "worst", left=3))
    out.append(f'<p class="note">armcal {_e(doc["armcal_version"])}</p>')
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- the report


def _report_row(label: str, data: Measurements, P, R) -> tuple[dict, np.ndarray, np.ndarray | None]:
    from armcal.geometry.metrics import error_report, orientation_errors, position_errors

    rot = R if data.has_orientation else None
    rep = error_report(data.position, data.rotation, P, rot)
    rep["label"] = label
    return rep, position_errors(data.position, P), (orientation_errors(data.rotation, rot) if rot is not None else None)


def build_report(model, data: Measurements, out_dir, *, robot=None, refit_base: bool = False, title: str | None = None) -> Path:
    """Evaluate ``model`` on ``data`` and write ``OUT/report.html`` and its PNGs; returns the page's path.

    Args:
        model: a model directory (or a fitted :class:`~armcal.calibrator.Calibrator`).
        data: the campaign to evaluate on (tracker frame).
        out_dir: output directory.
        robot: the nominal robot of the "before" row; default: the model's robot with its kinematics
            set back to the nominal values of its identification report (the model's robot
            itself when it has none).
        refit_base: register the model's base frame on ``data`` first (a new tracker placement).
        title: page title (default "armcal calibration report: <robot>").
    """
    from armcal._version import __version__
    from armcal.experiments import figures
    from armcal._io import atomic_path
    from armcal.calibrator import Calibrator, load
    from armcal.model.robot import load_robot

    cal = load(model) if not isinstance(model, Calibrator) else model
    model_name = str(model) if not isinstance(model, Calibrator) else "<memory>"
    if refit_base:
        cal = cal.refit_base(data)
    if data.has_orientation != bool(cal.orientation_) and cal.orientation_:
        data_o = "position only" if not data.has_orientation else "orientation"
        raise ArmcalError(f"the model was calibrated with orientations but the data are {data_o}; evaluate on data of the same kind")
    ident = None if cal.identification_ is None else cal.identification_.to_dict()
    model_robot = cal.geometric_.robot
    if robot is not None:
        nominal, where = load_robot(robot), f"the robot {robot}"
    elif ident and any(p.get("group") == "kinematics" for p in ident.get("parameters", [])):
        nominal, where = nominal_from_identification(model_robot, ident), "the model's nominal kinematics (from its identification report)"
    else:
        nominal, where = model_robot, "the model's kinematics"
    before = Calibrator(nominal, method="frames").fit(data)
    rows = []
    rep, ep_b, er_b = _report_row("before: frames only", data, *before.predict(data.q, data.session, data.target))
    rows.append(rep)
    if cal.networks_ is not None and cal.method != "dnn":
        rep, _, _ = _report_row(f"{cal.method} skeleton alone", data, *cal.geometric_.pose(data.q, data.session, data.target))
        rows.append(rep)
    rep, ep_a, er_a = _report_row(f"after: {cal.method}", data, *cal.predict(data.q, data.session, data.target))
    rows.append(rep)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = []
    images.append((Path(figures.error_distribution(ep_b, ep_a, unit="mm", title="Position error before and after calibration", path=out / "position_before_after.png", labels=("before", "after"))), "Position error before (frames only) and after calibration, mm"))
    if er_a is not None and er_b is not None:
        images.append((Path(figures.error_distribution(er_b, er_a, unit="deg", title="Orientation error before and after calibration", path=out / "orientation_before_after.png", labels=("before", "after"))), "Orientation error before (frames only) and after calibration, deg"))
    images.append((Path(figures.worst_poses_plot(ep_a, out / "worst_poses.png", unit="mm", title="Largest position errors after calibration", k=min(20, data.n), labels=[str(i + 1) for i in range(data.n)])), "The largest position errors after calibration, by data row (1-based), mm"))
    if cal.history_:
        images.append((Path(figures.training_curves(cal.history_, out / "training_curves.png", title=f"{cal.method}: training and validation loss")), "Training and validation loss per stage"))
    doc = {
        "title": title or f"armcal calibration report: {model_robot.name}",
        "model": model_name,
        "method": cal.method,
        "robot": model_robot.name,
        "data": data_summary(data),
        "identification": ident,
        "errors": rows,
        "before_note": f"Before: {where} with only the base and tool frames registered on these data (a frames fit). After: the model. Position mm, orientation deg.",
        "worst": worst_poses(data, ep_a, er_a),
        "armcal_version": __version__,
    }
    page = out / "report.html"
    with atomic_path(page) as tmp:
        tmp.write_text(render_html(doc, images), encoding="utf-8")
    return page
