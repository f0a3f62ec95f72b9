"""armcal report: the pieces by hand, and the page opened in a real headless Chromium."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from armcal.calibrator import Calibrator
from armcal.cli import main
from armcal.data.tables import read_measurements, write_measurements
from armcal.data.measurements import Measurements
from armcal.experiments.report import build_report, data_summary, nominal_from_identification, worst_poses
from armcal.model.robot import load_robot
from armcal.simulate import simulate

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _chromium() -> str:
    exe = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if exe is None:
        msg = "Chromium is not installed (/usr/bin/chromium): run scripts/install-chromium.sh (apt-get install chromium)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    return exe


def _browser(exe: str, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"chromium-profile-{len(list(tmp_path.glob('chromium-profile-*')))}"
    return subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args], capture_output=True, text=True, timeout=120)


class _Dom(HTMLParser):
    """Tables (rows of cell texts, by class), images (attributes), title and body attributes."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.body, self.title = {}, [], {}, ""
        self._table = self._row = self._cell = None
        self._in_title = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = self.tables.setdefault(a.get("class", ""), [])
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(a)
        elif tag == "body":
            self.body = a
        elif tag == "title":
            self._in_title = True

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self._table.append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None
        elif tag == "title":
            self._in_title = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._in_title:
            self.title += data


def _parse(text: str) -> _Dom:
    d = _Dom()
    d.feed(text)
    return d


# --------------------------------------------------------------------------- pure pieces


def test_nominal_from_identification_restores_the_table():
    robot = load_robot("ur10")
    dh = robot.dh_table().numpy()
    moved = dh.copy()
    moved[:, 0] += 0.3
    moved[:, 1] += np.radians(0.05)
    moved[2, 4] = np.radians(0.02)  # a beta on link 3
    ident = robot.with_dh_table(moved)
    params = []
    for j in range(6):
        for name, col, unit in (("a", 0, "mm"), ("alpha", 1, "deg"), ("d", 2, "mm"), ("theta", 3, "deg"), ("beta", 4, "deg")):
            if name == "beta" and j != 2:
                continue
            nom = dh[j, col] if unit == "mm" else np.degrees(dh[j, col])
            params.append({"name": f"{name}{j + 1}", "group": "kinematics", "unit": unit, "nominal": float(nom)})
    params.append({"name": "base[s].tx", "group": "base", "unit": "mm", "nominal": float("nan")})
    back = nominal_from_identification(ident, {"parameters": params})
    np.testing.assert_allclose(back.dh_table().numpy(), dh, atol=1e-12)
    assert nominal_from_identification(ident, None) is ident


def test_worst_poses_and_summary_by_hand():
    q = np.radians([[10, 0, 0, 0, 0, 0], [20, 0, 0, 0, 0, 0], [30, 0, 0, 0, 0, 0]], dtype=float)
    m = Measurements(q=q, position=np.zeros((3, 3)), session=["a", "b", "a"])
    w = worst_poses(m, [0.5, 2.0, 1.0], [0.1, 0.2, 0.3], k=2)
    assert [x["row"] for x in w] == [2, 3]
    assert w[0]["position_mm"] == 2.0 and w[0]["orientation_deg"] == 0.2 and w[0]["session"] == "b"
    assert w[1]["q_deg"][0] == pytest.approx(30.0)
    s = data_summary(m)
    assert s["n"] == 3 and s["sessions"] == {"a": 2, "b": 1} and not s["orientation"]
    assert s["joint_range_deg"][0] == pytest.approx([10.0, 30.0])


# --------------------------------------------------------------------------- the page in a browser


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    meas, _ = simulate("staubli_tx2_90l", "realistic", 160, seed=4)
    data_path = tmp / "data.csv"
    write_measurements(meas, data_path)
    cal = Calibrator("staubli_tx2_90l", method="hybrid", params={"max_epochs": 2, "patience": 2}, seed=0).fit(meas)
    cal.save(tmp / "model")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["report", str(tmp / "model"), str(data_path), "--out", str(tmp / "rep")])
    assert rc == 0
    return tmp, read_measurements(data_path), tmp / "rep" / "report.html"


def test_page_is_self_contained(page):
    _, _, html_path = page
    text = html_path.read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)\s*=\s*["'](?!data:)""", text)  # nothing loaded by URL
    assert "http://" not in text and "https://" not in text
    dom = _parse(text)
    assert len(dom.images) == 4 and all(i["src"].startswith("data:image/png;base64,") for i in dom.images)
    assert sorted(p.name for p in html_path.parent.glob("*.png")) == ["orientation_before_after.png", "position_before_after.png", "training_curves.png", "worst_poses.png"]


def test_page_in_headless_chromium(page, tmp_path):
    exe = _chromium()
    tmp, meas, html_path = page
    url = html_path.resolve().as_uri()
    run = _browser(exe, tmp_path, "--virtual-time-budget=5000", "--dump-dom", url)
    assert run.returncode == 0, run.stderr[-2000:]
    dom = _parse(run.stdout)
    assert dom.title == "armcal calibration report: staubli_tx2_90l"
    # every image decoded (the page's script wrote naturalWidth after load)
    assert len(dom.images) == 4
    assert all(int(i["data-natural-width"]) > 100 for i in dom.images)
    assert dom.body["data-images-decoded"] == "4"

    # the parameter table: one row per identified parameter of model.json, with its std
    meta = json.loads((tmp / "model" / "model.json").read_text())
    ident = [p for p in meta["identification"]["parameters"] if p["status"] == "identified"]
    rows = dom.tables["parameters"][1:]
    assert [r[0] for r in rows] == [p["name"] for p in ident]
    for r, p in zip(rows, ident):
        assert float(r[6]) == pytest.approx(p["std"], rel=1e-5)  # six significant digits

    # the error table: before (a frames fit of the nominal robot on the data) and after (the model)
    before = Calibrator("staubli_tx2_90l", method="frames").fit(meas).score(meas)  # independent of the report
    from armcal.calibrator import load

    model = load(tmp / "model").score(meas)
    err = {r[0]: r for r in dom.tables["errors"][1:]}
    assert set(err) == {"before: frames only", "hybrid skeleton alone", "after: hybrid"}
    for label, rep in (("before: frames only", before), ("after: hybrid", model)):
        row = err[label]
        assert row[1] == str(meas.n)
        assert row[2:7] == [f"{rep['position_mm'][k]:.4f}" for k in ("mean", "rmse", "max", "std", "p95")]
        assert row[7:12] == [f"{rep['orientation_deg'][k]:.4f}" for k in ("mean", "rmse", "max", "std", "p95")]
    assert float(err["after: hybrid"][3]) < float(err["before: frames only"][3])

    # the worst poses: ten rows, largest position error first, equal to the model's
    P, _ = load(tmp / "model").predict(meas.q, meas.session, meas.target)
    e = np.linalg.norm(P - meas.position, axis=1)
    worst = dom.tables["worst"][1:]
    assert len(worst) == 10
    assert [int(r[0]) for r in worst] == list(np.argsort(-e)[:10] + 1)
    assert worst[0][3] == f"{e.max():.4f}"

    # a screenshot that is not blank
    shot = tmp_path / "shot.png"
    run = _browser(exe, tmp_path, "--virtual-time-budget=5000", "--window-size=1200,2000", f"--screenshot={shot}", url)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[0] >= 1000 and img.shape[1] >= 1000
    assert img[..., :3].std() > 0.05  # text, tables and figures, not a uniform page


def test_report_of_a_geometric_model_with_a_given_nominal(tmp_path):
    meas, _ = simulate("ur10", "realistic", 80, seed=1)
    cal = Calibrator("ur10", method="lm").fit(meas)
    page = build_report(cal, meas, tmp_path, robot="ur10")
    dom = _parse(page.read_text(encoding="utf-8"))
    labels = [r[0] for r in dom.tables["errors"][1:]]
    assert labels == ["before: frames only", "after: lm"]
    fixed = dom.tables.get("fixed")
    assert fixed is None or fixed[0] == ["parameter", "group", "reason"]
    assert len(dom.images) == 3  # no training curves for a geometric model
