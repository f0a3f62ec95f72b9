"""A calibration report (a certificate, given the customer's metadata): one self-contained HTML
page (figures embedded as base64 PNG), its PNGs and, on request, its A4 PDF.

:func:`build_report` evaluates a model directory on a measurement campaign and writes
``OUT/report.html`` with

* the certificate header (customer, robot and serial number, instrument, operator, place,
  temperature, dates: :data:`armcal.experiments.certificate.META_KEYS`), the pass/fail verdicts
  against a tolerance, and the model's data provenance;
* whether the evaluation data are held out from the calibration data — when they are the same
  file (SHA-256 of the provenance) or share poses with the calibration file given, the page says
  so at the top and labels every figure in-sample;
* the ISO 9283 pose accuracy and repeatability of a cycles file, per commanded pose;

* the data: poses, sessions, targets, orientation or not, joint ranges (deg);
* the identification: every identified parameter with its standard deviation, and what the data
  could not identify (held fixed, with the reason), the condition number;
* the errors **before** — the nominal kinematics with only the base and tool frames registered
  on the data (a ``frames`` fit; the honest "uncalibrated" figure on tracker data) — and
  **after** — the model (and, for network models, its skeleton alone); position in mm,
  orientation in deg (eq. 8, 9);
* the cumulative error distributions before / after, the errors against the distance of the
  measured point from the robot base, the training curves of network models;
* the ten worst poses (position error), with their errors and joints (deg).

The page loads nothing from outside: no scripts, fonts or styles by URL. A tiny inline script
writes each image's ``naturalWidth`` into its ``data-natural-width`` attribute (and the number of
decoded images into ``body[data-images-decoded]``), so a headless browser's DOM dump shows that
the images decoded. Every mm and deg value is written by one function,
:func:`~armcal.experiments.certificate.format_value` (4 decimals); the identified parameters
keep 6 significant digits, as they mix mm, deg and dimensionless joint-error coefficients.
The print stylesheet lays the page out on A4.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from pathlib import Path

import numpy as np

from armcal.errors import ArmcalError
from armcal.data.measurements import Measurements
from armcal.data.modelstore import rejected_rows_items
from armcal.experiments.certificate import format_value, independence, print_pdf, provenance_items, read_meta, verdict

__all__ = ["nominal_from_identification", "data_summary", "worst_poses", "build_report", "render_html", "iso_tables"]

_STATS = ("mean", "rmse", "max", "std", "p95")
_KIN_COLUMNS = {"a": 0, "alpha": 1, "d": 2, "theta": 3, "beta": 4}
_KIN_NAME = re.compile(r"(a|alpha|d|theta|beta)(\d+)")

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;color:#222;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}
table.certificate{min-width:60%}table.certificate td,table.certificate th{text-align:left}table.certificate td:first-child{width:17em;font-weight:bold}
figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
.note{color:#555;font-size:.9em}
.warning{border:2px solid #b00;background:#fdecea;color:#600;padding:.5em .8em;font-weight:bold}
.heldout{border:1px solid #2a7;background:#eefaf2;padding:.4em .8em}
.unverified{border:1px solid #c80;background:#fff6e5;padding:.4em .8em}
td.PASS{color:#060;font-weight:bold}td.FAIL{color:#b00;font-weight:bold}
.overall{font-size:1.15em;font-weight:bold;padding:.4em .8em;border:2px solid #555;display:inline-block}
.overall.PASS{border-color:#060;color:#060}.overall.FAIL{border-color:#b00;color:#b00}
@page{size:A4;margin:14mm 12mm 14mm 12mm}
@media print{
 body{max-width:none;margin:0;padding:0;font-size:8.5pt}
 h1{font-size:15pt}h2{font-size:11pt;margin-top:1.1em;break-after:avoid}h3{font-size:9.5pt;break-after:avoid}
 table{font-size:7.5pt;break-inside:avoid}th,td{padding:.12em .35em}
 figure{break-inside:avoid;margin:.5em 0}.keep{break-inside:avoid}img{max-width:100%;max-height:95mm;border:none}
 .warning,.heldout,.unverified,.overall{break-inside:avoid;-webkit-print-color-adjust:exact;print-color-adjust:exact}
 th{-webkit-print-color-adjust:exact;print-color-adjust:exact}
}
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
                "row": data.file_row(int(i)),  # the data file's own row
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


def _sig(x) -> str:
    """Six significant digits: the identified parameters only (they span mm, deg and
    dimensionless joint-error coefficients of 1e-6); every mm and deg value elsewhere is
    :func:`format_value`."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.6g}"


def _table(header: list[str], rows: list[list], cls: str = "", left: int = 1, cell_cls=None) -> str:
    """An HTML table; ``cell_cls(i, value)`` may give a cell a class (e.g. the verdict's)."""
    th = "".join(f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>" for i, h in enumerate(header))
    body = []
    for r in rows:
        tds = []
        for i, c in enumerate(r):
            cls_c = " ".join(x for x in ("l" if i < left else "", cell_cls(i, c) if cell_cls else "") if x)
            tds.append(f'<td class="{cls_c}">{_e(c)}</td>' if cls_c else f"<td>{_e(c)}</td>")
        body.append(f"<tr>{''.join(tds)}</tr>")
    return f'<table class="{_e(cls)}"><thead><tr>{th}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def _verdict_cls(i, c) -> str:
    return c if c in ("PASS", "FAIL") else ""


def _img(path: Path, alt: str) -> str:
    b64 = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<figure><img alt="{_e(alt)}" data-file="{_e(Path(path).name)}" src="data:image/png;base64,{b64}"><figcaption class="note">{_e(alt)}</figcaption></figure>'


def _header_html(doc: dict) -> list[str]:
    """Title, the certificate's metadata, the independence of the data, the verdicts."""
    from armcal.experiments.certificate import meta_rows

    s, ind = doc["data"], doc["independence"]
    out = [f"<h1>{_e(doc['heading'])}</h1>"]
    if ind["status"] == "in-sample":
        out.append(f'<p class="warning" id="in-sample">IN-SAMPLE: {_e(ind["text"])}</p>')
    out.append(f'<p class="note">model <code>{_e(doc["model"])}</code> ({_e(doc["method"])}), robot {_e(doc["robot"])}; data <code>{_e(s["source"])}</code>. Lengths mm, angles deg.</p>')
    meta = doc.get("certificate") or {}
    if meta:
        out.append(_table(["item", "value"], [list(r) for r in meta_rows(meta)], "certificate", left=2))
    if ind["status"] != "in-sample":
        out.append(f'<p class="{_e(ind["status"])}" id="independence">{_e(ind["text"])}</p>')
    if doc.get("verdicts"):
        v = doc["verdicts"]
        out.append('<h2 id="verdict">Verdict</h2>')
        out.append(f'<p class="overall {_e(v["overall"])}">Overall: {_e(v["overall"])} (tolerance {_e(format_value(v["tolerance_mm"]))} mm)</p>')
        out.append(_table(["criterion", "basis", "value mm", "tolerance mm", "verdict"], v["rows"], "verdicts", left=2, cell_cls=_verdict_cls))
        out.append(f'<p class="note">{_e(v["note"])}</p>')
    return out


def _provenance_html(doc: dict) -> list[str]:
    s = doc["data"]
    out = ['<h2 id="provenance">Data and provenance</h2>']
    rows = [[k, v] for k, v in doc["provenance"]]
    out.append(_table(["calibration (from the model)", "value"], rows, "provenance", left=2))
    if not isinstance(doc.get("provenance_raw"), dict):
        out.append('<p class="note">This model directory records no provenance of its calibration data (written before armcal kept it).</p>')
    out.append(
        _table(
            ["evaluation data", "value"],
            [
                ["file", s["source"]],
                ["SHA-256", doc.get("data_sha256") or "–"],
                ["poses", s["n"]],
                ["sessions", ", ".join(f"{k} ({v})" for k, v in s["sessions"].items())],
                ["targets", ", ".join(f"{k} ({v})" for k, v in s["targets"].items())],
                ["orientation", "yes" if s["orientation"] else "no (position only)"],
            ],
            "summary",
            left=2,
        )
    )
    out.append(_table(["joint", "min deg", "max deg"], [[f"q{j + 1}", format_value(lo), format_value(hi)] for j, (lo, hi) in enumerate(s["joint_range_deg"])], "joints"))
    return out


def _errors_html(doc: dict) -> list[str]:
    out = ['<h2 id="errors">Errors before and after calibration</h2>', f'<p class="note">{_e(doc["before_note"])}</p>']
    head = ["model", "n", *[f"pos {k} mm" for k in _STATS], *[f"ori {k} deg" for k in _STATS]]
    for key, cls in (("errors", "errors"), ("stored_heldout", "stored")):
        rows = []
        for r in doc.get(key) or []:
            p, o = r["position_mm"], r["orientation_deg"] or {}
            rows.append([r["label"], r["n"], *[format_value(p[k]) for k in _STATS], *[format_value(o.get(k)) for k in _STATS]])
        if rows and key == "stored_heldout":
            out.append(f'<h3>Held-out file of the calibration run: <code>{_e(doc["stored_heldout_data"])}</code></h3>')
        if rows:
            out.append(_table(head, rows, cls))
    return out


def _iso_html(doc: dict) -> list[str]:
    iso = doc.get("iso9283")
    if not iso:
        return []
    out = ['<h2 id="iso9283">ISO 9283 pose accuracy and repeatability</h2>',
           f'<p class="note">{_e(iso["note"])}</p>']
    for cmd, rows in iso["tables"].items():
        if cmd:
            out.append(f"<h3>{_e(cmd)} commands</h3>")
        out.append(_table(iso["header"], rows, "iso9283", left=1))
    return out


def _parameters_html(ident, method) -> list[str]:
    out = ['<div class="keep"><h2 id="parameters">Identified parameters</h2>']  # the heading stays with its table
    if not ident:
        out.append(f'<p class="note">This model ({_e(method)}) has no identification report.</p></div>')
        return out
    cond = ident.get("condition_number")
    cond = f"{cond:.3g}" if isinstance(cond, (int, float)) else cond
    out.append(
        f'<p class="note">{_e(ident.get("method"))}: {_e(ident.get("status"))}, {_e(ident.get("n_identified"))} parameters identified from {_e(ident.get("n_poses"))} poses; '
        f'rank {_e(ident.get("rank"))} of {_e(ident.get("n_candidates"))} candidates, condition number {_e(cond)}. Values to 6 significant digits.</p>'
    )
    rows = [
        [p["name"], p["group"], p["unit"], _sig(p["nominal"]), _sig(p["value"]), _sig(p["value"] - p["nominal"]), _sig(p.get("std"))]
        for p in ident.get("parameters", [])
        if p.get("status") == "identified"
    ]
    out.append(_table(["parameter", "group", "unit", "nominal", "identified", "change", "std"], rows, "parameters", left=3) + "</div>")
    fixed = [[p["name"], p["group"], p.get("reason", "")] for p in ident.get("parameters", []) if p.get("status") != "identified" and p.get("reason") and not str(p.get("reason")).startswith("not fitted")]
    out.append("<h3>Not identifiable from these data (held fixed)</h3>")
    out.append(_table(["parameter", "group", "reason"], fixed, "fixed", left=3) if fixed else '<p class="note">none: every candidate parameter was identified.</p>')
    return out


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
        *_header_html(doc),
        *_errors_html(doc),
        *_iso_html(doc),
        *_provenance_html(doc),
        *_parameters_html(doc.get("identification"), doc["method"]),
        '<h2 id="figures">Figures</h2>',
        *[_img(p, cap) for p, cap in images],
        '<h2 id="worst">Worst poses (position error)</h2>',
    ]
    wrows = [[w["row"], w["session"], w["target"], format_value(w["position_mm"]), format_value(w["orientation_deg"]), *[format_value(x) for x in w["q_deg"]]] for w in doc["worst"]]
    out.append(_table(["row", "session", "target", "pos mm", "ori deg", *[f"q{j + 1} deg" for j in range(len(s["joint_range_deg"]))]], wrows, "worst", left=3))
    out.append(f'<p class="note">armcal {_e(doc["armcal_version"])}</p>')
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- ISO 9283 and verdicts

_ISO_COLUMNS = ("AP_P", "AP_x", "AP_y", "AP_z", "RP_l", "AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")


def iso_tables(report: dict, tolerance_mm: float | None = None) -> dict:
    """The tables of an :func:`armcal.iso9283.iso9283_report` (``{command: {pose: ...}}``):
    ``{"header", "tables": {command: rows}}``, AP_P…RP_l in mm and the angles in deg, with a
    verdict column of AP_P against ``tolerance_mm`` when given."""
    units = ["mm"] * 5 + ["deg"] * 6
    header = ["pose", "n", *[f"{c} {u}" for c, u in zip(_ISO_COLUMNS, units)]]
    if tolerance_mm is not None:
        header.append("AP_P verdict")
    tables = {}
    for cmd, poses in report.items():
        rows = []
        for pose, r in poses.items():
            row = [pose, r.n, *[format_value(getattr(r, c)) for c in _ISO_COLUMNS]]
            if tolerance_mm is not None:
                row.append(verdict(r.AP_P, tolerance_mm))
            rows.append(row)
        tables[cmd] = rows
    return {"header": header, "tables": tables}


def _verdicts(tolerance_mm: float, ind: dict, after: dict, stored: dict | None, iso: dict | None) -> dict:
    """The verdict rows: the held-out p95 position error, and the largest AP_P of each ISO
    command group, against the tolerance; the overall verdict from the p95 and the AP_P of the
    compensated commands (else of the only group)."""
    rows, counted = [], []
    if ind["status"] != "in-sample":
        p95, basis = after["position_mm"]["p95"], f"p95 position error, {after['label']}, {ind['status']} data ({after['n']} poses)"
    elif stored is not None:
        p95, basis = stored["after"]["position_mm"]["p95"], f"p95 position error, held-out file of the calibration run ({stored['after']['n']} poses)"
    else:
        p95, basis = None, "p95 position error: not issued, the evaluation data are in-sample and the model holds no held-out scores"
    rows.append(["held-out p95 position error", basis, format_value(p95), format_value(tolerance_mm), verdict(p95, tolerance_mm)])
    counted.append(rows[-1][-1])
    if iso is not None:
        groups = list(iso)
        decisive = "compensated" if "compensated" in groups else (groups[0] if len(groups) == 1 else None)
        for cmd, poses in iso.items():
            worst = max(r.AP_P for r in poses.values())
            label = f"ISO 9283 AP_P, {cmd + ' commands' if cmd else 'all poses'}"
            rows.append([label, f"largest AP_P of {len(poses)} poses", format_value(worst), format_value(tolerance_mm), verdict(worst, tolerance_mm)])
            if cmd == decisive:
                counted.append(rows[-1][-1])
    overall = "FAIL" if "FAIL" in counted else ("PASS" if all(v == "PASS" for v in counted) else "NOT ISSUED")
    note = "Overall: the held-out p95 position error and, with ISO 9283 cycles, the AP_P of every compensated pose (of every pose without a command column) must not exceed the tolerance."
    if ind["status"] == "unverified":
        note += " The independence of the evaluation data could not be verified (see above)."
    return {"tolerance_mm": float(tolerance_mm), "rows": rows, "overall": overall, "note": note}


# --------------------------------------------------------------------------- the report


def _report_row(label: str, data: Measurements, P, R) -> tuple[dict, np.ndarray, np.ndarray | None]:
    from armcal.geometry.metrics import error_report, orientation_errors, position_errors

    rot = R if data.has_orientation else None
    rep = error_report(data.position, data.rotation, P, rot)
    rep["label"] = label
    return rep, position_errors(data.position, P), (orientation_errors(data.rotation, rot) if rot is not None else None)


def _model_meta(model) -> dict:
    """model.json of a model directory (already checked by ``load``); {} for an in-memory model."""
    if not isinstance(model, (str, Path)):
        return {}
    try:
        return json.loads((Path(model) / "model.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _figures(out: Path, cal, data: Measurements, errs: dict, tolerance_mm) -> list[tuple[Path, str]]:
    """The report's PNGs: cumulative distributions before/after, errors against the distance of
    the measured point from the robot base, the training curves of a network model."""
    from armcal.experiments import figures

    ep_b, ep_a, er_b, er_a = errs["ep_b"], errs["ep_a"], errs["er_b"], errs["er_a"]
    tag = errs["tag"]
    images = [(figures.error_cdf({"before": ep_b, f"after{tag}": ep_a}, out / "position_before_after.png", unit="mm", title="Position error: cumulative distribution", tolerance=tolerance_mm),
               f"Fraction of the {data.n} poses with a position error up to x, before (frames only) and after calibration{tag}; dots: 95th percentiles")]
    if er_a is not None and er_b is not None:
        images.append((figures.error_cdf({"before": er_b, f"after{tag}": er_a}, out / "orientation_before_after.png", unit="deg", title="Orientation error: cumulative distribution"),
                       f"Fraction of the poses with an orientation error up to x, before and after calibration{tag}; dots: 95th percentiles"))
    P_base, _ = cal.geometric_.to_base(data.position, None, data.session)
    dist = np.linalg.norm(P_base, axis=1)
    images.append((figures.error_versus(dist, {"before": ep_b, f"after{tag}": ep_a}, out / "worst_poses.png", xlabel="distance of the measured point from the robot base (mm)", unit="mm",
                                        title="Position error against reach", k_labels=5, labels=[str(i + 1) for i in range(data.n)]),
                   "Position error of each pose against the distance of its measured point from the robot base (mm); the five largest errors after calibration are labelled with their data row"))
    if cal.history_:
        images.append((figures.training_curves(cal.history_, out / "training_curves.png", title=f"{cal.method}: training and validation loss"), "Training and validation loss per stage"))
    return [(Path(p), c) for p, c in images]


def _iso(iso9283, source, tolerance_mm) -> dict | None:
    """The page tables of an ISO 9283 report (None without one)."""
    if iso9283 is None:
        return None
    tables = iso_tables(iso9283, tolerance_mm)
    tables["note"] = (f"Cycles file {source}: attained poses mapped from the tracker frame into the robot base frame with the model's base frames; "
                      "AP and RP as ISO 9283 §7.2, §7.3 (RP_l = l̄ + 3 S_l); positions mm, angles deg (fixed-axis a, b, c).")
    return tables


def _error_rows(cal, data: Measurements, robot, ident: dict | None, tag: str) -> tuple[list[dict], str, dict]:
    """The error rows before (a frames fit of the nominal robot on ``data``), of a network
    model's skeleton, and after; where the nominal robot came from; the per-pose errors
    ``{"ep_b", "ep_a" (mm), "er_b", "er_a" (deg or None), "tag"}``."""
    from armcal.calibrator import Calibrator
    from armcal.model.robot import load_robot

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
        rep, _, _ = _report_row(f"{cal.method} skeleton alone{tag}", data, *cal.geometric_.pose(data.q, data.session, data.target))
        rows.append(rep)
    rep, ep_a, er_a = _report_row(f"after: {cal.method}{tag}", data, *cal.predict(data.q, data.session, data.target))
    rows.append(rep)
    return rows, where, {"ep_b": ep_b, "ep_a": ep_a, "er_b": er_b, "er_a": er_a, "tag": tag}


def _same_data(stored: dict, data: Measurements, data_path) -> bool:
    """The calibration run's held-out file (``model.json`` ``heldout``) is the evaluation data:
    the same SHA-256 where both are known, else the same file name and pose count."""
    from armcal.experiments.certificate import data_sha256

    sha = stored.get("data_sha256")
    if sha and data_path is not None and data_sha256(data_path):
        return sha == data_sha256(data_path)
    n = (stored.get("after") or {}).get("n")
    return data_path is not None and Path(str(stored.get("data", ""))).name == Path(str(data_path)).name and n == data.n


def build_report(model, data: Measurements, out_dir, *, robot=None, refit_base: bool = False, title: str | None = None,
                 meta=None, iso9283: dict | None = None, iso9283_source: str = "", tolerance_mm: float | None = None, data_path=None, train: Measurements | None = None,
                 pdf: bool = False) -> Path:
    """Evaluate ``model`` on ``data`` and write ``OUT/report.html`` and its PNGs (and
    ``OUT/report.pdf``); returns the page's path.

    Args:
        model: a model directory (or a fitted :class:`~armcal.calibrator.Calibrator`).
        data: the campaign to evaluate on (tracker frame).
        out_dir: output directory.
        robot: the nominal robot of the "before" row; default: the model's robot with its kinematics
            set back to the nominal values of its identification report (the model's robot
            itself when it has none).
        refit_base: register the model's base frame on ``data`` first (a new tracker placement).
        title: page title (default "armcal calibration report: <robot>").
        meta: the certificate's metadata: a TOML path or a dict (keys
            :data:`~armcal.experiments.certificate.META_KEYS`).
        iso9283: an ISO 9283 report, ``armcal.iso9283.iso9283_report(read_cycles(FILE),
            load(model).geometric_)`` (``{command: {pose: PoseCharacteristics}}``).
        iso9283_source: the cycles file's name, for the page.
        tolerance_mm: pass/fail verdicts of the held-out p95 position error and of each AP_P.
        data_path: the file ``data`` was read from (its SHA-256 is compared with the model's
            provenance).
        train: the calibration data, to check that ``data`` shares no pose with them.
        pdf: print the page to ``OUT/report.pdf`` (A4) with headless Chromium.
    """
    from armcal._version import __version__
    from armcal._io import atomic_path
    from armcal.calibrator import Calibrator, load
    from armcal.experiments.certificate import check_meta, data_sha256

    if tolerance_mm is not None and not (math.isfinite(float(tolerance_mm)) and float(tolerance_mm) > 0):
        raise ArmcalError(f"the tolerance must be a positive number of mm, found {tolerance_mm!r}")
    certificate = None if meta is None else (check_meta(meta) if isinstance(meta, dict) else read_meta(meta))
    cal = load(model) if not isinstance(model, Calibrator) else model
    model_name = str(model) if not isinstance(model, Calibrator) else "<memory>"
    mj = _model_meta(model)
    if refit_base:
        cal = cal.refit_base(data)
    if data.has_orientation != bool(cal.orientation_) and cal.orientation_:
        data_o = "position only" if not data.has_orientation else "orientation"
        raise ArmcalError(f"the model was calibrated with orientations but the data are {data_o}; evaluate on data of the same kind")
    overlap = getattr(cal, "training_overlap", None)  # the training-pose fingerprints, where the model has them
    ind = independence(mj, data, data_path, train, seen=overlap(data) if callable(overlap) else None)
    tag = " (in-sample)" if ind["status"] == "in-sample" else ""
    ident = None if cal.identification_ is None else cal.identification_.to_dict()
    model_robot = cal.geometric_.robot
    rows, where, errs = _error_rows(cal, data, robot, ident, tag)
    stored = mj.get("heldout") if isinstance(mj.get("heldout"), dict) else None
    stored_table = None if stored is None or _same_data(stored, data, data_path) else stored  # one "before" figure per data set
    iso_doc = _iso(iso9283, iso9283_source, tolerance_mm)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = _figures(out, cal, data, errs, tolerance_mm)
    doc = {
        "title": title or f"armcal calibration report: {model_robot.name}",
        "heading": ("Calibration certificate" if certificate else "Calibration report") + f": {model_robot.name}",
        "model": model_name,
        "method": cal.method,
        "robot": model_robot.name,
        "certificate": certificate,
        "independence": ind,
        "provenance": (provenance_items(mj) if mj else [("armcal version", __version__)]) + rejected_rows_items(mj or {}),
        "provenance_raw": mj.get("provenance"),
        "data": data_summary(data),
        "data_sha256": None if data_path is None else data_sha256(data_path),
        "identification": ident,
        "errors": rows,
        "stored_heldout": None if stored_table is None else [dict(stored["before"], label="before: frames only"), dict(stored["after"], label=f"after: {cal.method}")],
        "stored_heldout_data": None if stored_table is None else Path(str(stored.get("data", "?"))).name,
        "iso9283": iso_doc,
        "verdicts": None if tolerance_mm is None else _verdicts(float(tolerance_mm), ind, rows[-1], stored, iso9283),
        "before_note": f"Evaluation data ({ind['status']}{'; the held-out file of the calibration run' if stored is not None and stored_table is None else ''}). Before: {where} with only the base and tool frames registered on these data (a frames fit). After: the model. Position mm, orientation deg.",
        "worst": worst_poses(data, errs["ep_a"], errs["er_a"]),
        "armcal_version": __version__,
    }
    page = out / "report.html"
    with atomic_path(page) as tmp:
        tmp.write_text(render_html(doc, images), encoding="utf-8")
    if pdf:
        print_pdf(page, out / "report.pdf")
    return page
