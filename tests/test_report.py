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
        rc = main(["report", str(tmp / "model"), str(data_path), "--out", str(tmp / "rep"), "--train", str(data_path)])  # in-sample, and said so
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
    assert set(err) == {"before: frames only", "hybrid skeleton alone (in-sample)", "after: hybrid (in-sample)"}
    for label, rep in (("before: frames only", before), ("after: hybrid (in-sample)", model)):
        row = err[label]
        assert row[1] == str(meas.n)
        assert row[2:7] == [f"{rep['position_mm'][k]:.4f}" for k in ("mean", "rmse", "max", "std", "p95")]
        assert row[7:12] == [f"{rep['orientation_deg'][k]:.4f}" for k in ("mean", "rmse", "max", "std", "p95")]
    assert float(err["after: hybrid (in-sample)"][3]) < float(err["before: frames only"][3])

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
    page = build_report(cal, meas, tmp_path, robot="ur10", train=meas)
    dom = _parse(page.read_text(encoding="utf-8"))
    labels = [r[0] for r in dom.tables["errors"][1:]]
    assert labels == ["before: frames only", "after: lm (in-sample)"]
    fixed = dom.tables.get("fixed")
    assert fixed is None or fixed[0] == ["parameter", "group", "reason"]
    assert len(dom.images) == 3  # no training curves for a geometric model


# --------------------------------------------------------------------------- the certificate

from armcal.experiments.certificate import META_KEYS, MetaError, check_meta, format_value, independence, read_meta, verdict  # noqa: E402
from armcal.experiments.report import iso_tables  # noqa: E402

META_TOML = """
customer = "ACME Robotics"
robot_model = "TX2-90L"
robot_serial = "SN-TX2-777"
controller = "CS9"
instrument = "Leica AT960"
instrument_serial = "LT-4242"
operator = "A. Operator"
place = "Hall 4"
temperature_c = 20.5
measurement_date = 2026-12-14
calibration_date = "2026-12-15"
"""


def _pdf_tool(name: str) -> str:
    exe = shutil.which(name)
    if exe is None:
        pytest.fail(f"{name} (Debian package poppler-utils) is not installed: run make test (scripts/install-chromium.sh installs it)")
    return exe


def test_format_value_and_verdict_by_hand():
    assert format_value(0.123456) == "0.1235" and format_value(12) == "12.0000"
    assert format_value(None) == "–" and format_value(float("nan")) == "–"
    assert verdict(0.5, 0.5) == "PASS" and verdict(0.50001, 0.5) == "FAIL" and verdict(None, 0.5) == "–"


def test_meta_file_keys_and_errors(tmp_path):
    f = tmp_path / "meta.toml"
    f.write_text(META_TOML, encoding="utf-8")
    meta = read_meta(f)
    assert list(meta) == list(META_KEYS)  # every key, in the certificate's order
    assert check_meta(meta) == meta  # checking twice gives the same
    f.write_text('robot_serial = "x"\nserial = "y"\n', encoding="utf-8")
    with pytest.raises(MetaError, match=r"unknown key\(s\) 'serial'; valid keys: customer, robot_model, robot_serial"):
        read_meta(f)
    f.write_text('temperature_c = "warm"\n', encoding="utf-8")
    with pytest.raises(MetaError, match="temperature_c must be a number"):
        read_meta(f)
    f.write_text("customer = \n", encoding="utf-8")
    with pytest.raises(MetaError, match="not a valid TOML file"):
        read_meta(f)


def test_independence_by_hash_and_poses(tmp_path):
    import hashlib

    meas, _ = simulate("ur10", "realistic", 20, seed=3)
    path = tmp_path / "d.csv"
    write_measurements(meas, path)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    assert independence({"provenance": {"data_sha256": sha}}, meas, path)["status"] == "in-sample"
    assert independence({"provenance": {"data": {"sha256": sha.upper()}}}, meas, path)["status"] == "in-sample"
    assert independence({"provenance": {"data_sha256": "0" * 64}}, meas, path)["status"] == "held-out"
    assert independence({}, meas, path)["status"] == "unverified"
    assert independence({}, meas, path, train=read_measurements(path))["status"] == "in-sample"
    test, _ = simulate("ur10", "realistic", 20, seed=4)
    ind = independence({}, test, None, train=meas)
    assert ind["status"] == "held-out" and ind["shared"] == 0


def test_iso_tables_follow_iso9283():
    from armcal.iso9283 import pose_characteristics

    rng = np.random.default_rng(0)
    P = np.array([1.0, 2.0, 3.0]) + 0.01 * rng.standard_normal((5, 3))
    r = pose_characteristics([1.0, 2.0, 2.9], P)
    t = iso_tables({"": {"P1": r}}, tolerance_mm=0.05)
    row = t["tables"][""][0]
    assert t["header"][:3] == ["pose", "n", "AP_P mm"] and t["header"][-1] == "AP_P verdict"
    assert row[:3] == ["P1", 5, f"{r.AP_P:.4f}"] and row[6] == f"{r.RP_l:.4f}" and row[-1] == ("PASS" if r.AP_P <= 0.05 else "FAIL")
    assert row[7] == "–"  # no orientation


@pytest.fixture(scope="module")
def certificate(tmp_path_factory):
    """A small campaign on a virtual TX2-90L: calibration file, held-out file of the same arm,
    an ISO 9283 cube test with compensated commands, the metadata; the certificate as PDF."""
    from armcal.iso9283 import cube_test
    from armcal.simulate import play

    tmp = tmp_path_factory.mktemp("certificate")
    meas, truth = simulate("staubli_tx2_90l", "realistic", 150, seed=5)
    test_q = simulate("staubli_tx2_90l", "realistic", 60, seed=6)[0].q
    held = play(truth, test_q, session=truth.sessions[0], target=truth.targets[0], seed=7)
    write_measurements(meas, tmp / "train.csv")
    write_measurements(held, tmp / "test.csv")
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(meas)
    cal.save(tmp / "model")
    cube_test(truth, cal, cycles=3, seed=1).to_csv(tmp / "iso.csv", index=False)
    (tmp / "meta.toml").write_text(META_TOML, encoding="utf-8")
    return tmp


def _report(tmp, data, out, *extra):
    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        rc = main(["report", str(tmp / "model"), str(tmp / data), "--out", str(tmp / out), *extra])
    return rc, buf.getvalue(), err.getvalue()


def test_certificate_pdf_in_chromium(certificate):
    _chromium()
    pdfinfo, pdftotext = _pdf_tool("pdfinfo"), _pdf_tool("pdftotext")
    tmp = certificate
    rc, out, err = _report(tmp, "test.csv", "cert", "--meta", str(tmp / "meta.toml"), "--iso9283", str(tmp / "iso.csv"),
                           "--tolerance-mm", "0.8", "--train", str(tmp / "train.csv"), "--pdf")
    assert rc == 0, err
    pdf = tmp / "cert" / "report.pdf"
    info = subprocess.run([pdfinfo, str(pdf)], capture_output=True, text=True, check=True).stdout
    pages = int(re.search(r"^Pages:\s+(\d+)", info, re.M).group(1))
    assert pages > 0 and "A4" in info
    text = subprocess.run([pdftotext, "-layout", str(pdf), "-"], capture_output=True, text=True, check=True).stdout
    assert "SN-TX2-777" in text and "LT-4242" in text and "ACME Robotics" in text
    assert re.search(r"Overall: (PASS|FAIL)", text)
    assert "IN-SAMPLE" not in text and "held out from the calibration" in text

    dom = _parse((tmp / "cert" / "report.html").read_text(encoding="utf-8"))
    from armcal.calibrator import load

    p95 = load(tmp / "model").score(read_measurements(tmp / "test.csv"))["position_mm"]["p95"]
    v = dom.tables["verdicts"]
    assert v[1][2] == f"{p95:.4f}" and v[1][4] == ("PASS" if p95 <= 0.8 else "FAIL")
    assert [r[0] for r in v[1:]] == ["held-out p95 position error", "ISO 9283 AP_P, nominal commands", "ISO 9283 AP_P, compensated commands"]
    overall = "PASS" if v[1][4] == v[3][4] == "PASS" else "FAIL"
    assert f"Overall: {overall}" in text
    iso = dom.tables["iso9283"]
    assert len(iso) == 2 * 6  # two command groups, a header and five poses each
    assert len(dom.tables["certificate"]) == 1 + len(META_KEYS)


def test_certificate_says_in_sample(certificate):
    tmp = certificate
    rc, _, err = _report(tmp, "train.csv", "insample", "--train", str(tmp / "train.csv"), "--tolerance-mm", "1")
    assert rc == 0, err
    text = (tmp / "insample" / "report.html").read_text(encoding="utf-8")
    dom = _parse(text)
    assert 'class="warning" id="in-sample">IN-SAMPLE' in text
    assert text.index("IN-SAMPLE") < text.index('id="errors"')  # at the top
    assert [r[0] for r in dom.tables["errors"][1:]] == ["before: frames only", "after: lm (in-sample)"]
    assert dom.tables["verdicts"][1][-1] == "–"  # no held-out scores in the model: no verdict
    assert "NOT ISSUED" in text


def test_report_meta_errors_are_one_line(certificate, tmp_path):
    tmp = certificate
    bad = tmp_path / "bad.toml"
    bad.write_text("customer = [1,\n", encoding="utf-8")
    rc, _, err = _report(tmp, "test.csv", "x1", "--meta", str(bad))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not a valid TOML" in err
    bad.write_text('serial_number = "1"\n', encoding="utf-8")
    rc, _, err = _report(tmp, "test.csv", "x2", "--meta", str(bad))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "valid keys: " + ", ".join(META_KEYS) in err
    assert not (tmp / "x1").exists() and not (tmp / "x2").exists()


def test_report_help_names_the_meta_keys(capsys):
    with pytest.raises(SystemExit):
        main(["report", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    for key in META_KEYS:
        assert key in help_text


def test_one_before_figure_per_data_set(certificate, tmp_path, capsys):
    """A model calibrated with --test: its report on that held-out file shows one "before" row
    (not the stored one beside the report's own), on other data the stored table too."""
    assert main(["calibrate", str(certificate / "train.csv"), "--robot", "staubli_tx2_90l", "--method", "lm", "--test", str(certificate / "test.csv"), "--out", str(tmp_path / "m")]) == 0
    capsys.readouterr()
    test, train = read_measurements(certificate / "test.csv"), read_measurements(certificate / "train.csv")
    page = build_report(tmp_path / "m", test, tmp_path / "r1", data_path=certificate / "test.csv").read_text(encoding="utf-8")
    dom = _parse(page)
    assert page.count("before: frames only") == 1 and "stored" not in dom.tables and "the held-out file of the calibration run" in page
    dom = _parse(build_report(tmp_path / "m", train, tmp_path / "r2", data_path=certificate / "train.csv").read_text(encoding="utf-8"))
    assert [r[0] for r in dom.tables["stored"][1:]] == ["before: frames only", "after: lm"]
