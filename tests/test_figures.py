"""Figures: each writes a real PNG, handles the edge cases, rejects bad input, leaks no figure."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from armcal.experiments import figures
from armcal.errors import ArmcalError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_png(path, min_size=(300, 200)):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 5000  # a drawn figure, not an empty canvas
    # IHDR: width and height as big-endian uint32 at bytes 16..24
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert w >= min_size[0] and h >= min_size[1]
    try:
        from PIL import Image
    except ImportError:
        return
    with Image.open(path) as im:
        im.load()
        assert im.size == (w, h)
        assert len(im.convert("RGB").getcolors(maxcolors=1 << 20) or []) > 20  # not blank
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp.png")]  # no temp file left


@pytest.fixture(autouse=True)
def no_figure_leak():
    import matplotlib.pyplot as plt

    before = set(plt.get_fignums())
    yield
    assert set(plt.get_fignums()) == before == set()


def _history(stages=("position", "orientation"), n=30, val=True):
    rng = np.random.default_rng(0)
    out = []
    for i, name in enumerate(stages):
        train = list(np.exp(-np.linspace(0, 3, n)) + 0.01 * rng.random(n) + 0.02)
        out.append({"name": name, "loss": "L1 (mm)" if i == 0 else "Frobenius", "train": train,
                    "val": [t * 1.1 for t in train] if val else [], "best_epoch": n - 3, "seconds": 1.5})
    return {"stages": out}


def test_violin_plot_several_methods(tmp_path):
    rng = np.random.default_rng(1)
    errs = {"nominal": rng.gamma(4, 0.2, 300), "lm": rng.gamma(3, 0.02, 300), "hybrid": rng.gamma(3, 0.007, 280)}
    p = figures.violin_plot(errs, unit="mm", title="Position error", path=tmp_path / "sub" / "v.png")
    assert p == tmp_path / "sub" / "v.png"
    assert_png(p)


def test_violin_plot_single_method_linear_and_log(tmp_path):
    e = np.random.default_rng(2).gamma(2, 0.01, 50)
    a = figures.violin_plot({"hybrid": e}, unit="deg", title="one", path=tmp_path / "a.png", log=False)
    b = figures.violin_plot({"hybrid": e}, unit="deg", title="one", path=tmp_path / "b.png", log=True)
    assert_png(a)
    assert_png(b)
    assert a.read_bytes() != b.read_bytes()


def test_violin_plot_degenerate_methods(tmp_path):
    errs = {"perfect": np.zeros(10), "single": np.array([0.3]), "normal": np.array([0.1, 0.2, 0.4, 0.3])}
    assert_png(figures.violin_plot(errs, unit="mm", title="edge cases", path=tmp_path / "v.png"))
    assert_png(figures.violin_plot(errs, unit="mm", title="edge cases", path=tmp_path / "w.png", log=True))


def test_auto_log_scale_choice():
    assert figures._auto_log([np.full(5, 1.0), np.full(5, 0.01)])
    assert not figures._auto_log([np.full(5, 1.0), np.full(5, 0.1)])
    assert not figures._auto_log([np.full(5, 1.0)])
    assert not figures._auto_log([np.zeros(5), np.full(5, 1.0)])


def test_violin_plot_rejects_bad_input(tmp_path):
    with pytest.raises(ArmcalError, match="non-empty dict"):
        figures.violin_plot({}, unit="mm", title="", path=tmp_path / "v.png")
    with pytest.raises(ArmcalError, match="empty"):
        figures.violin_plot({"a": []}, unit="mm", title="", path=tmp_path / "v.png")
    with pytest.raises(ArmcalError, match="NaN"):
        figures.violin_plot({"a": [0.1, np.nan]}, unit="mm", title="", path=tmp_path / "v.png")
    with pytest.raises(ArmcalError, match="1-D"):
        figures.violin_plot({"a": np.ones((3, 3))}, unit="mm", title="", path=tmp_path / "v.png")
    with pytest.raises(ArmcalError, match=r"\.png"):
        figures.violin_plot({"a": [0.1, 0.2]}, unit="mm", title="", path=tmp_path / "v.pdf")
    assert list(tmp_path.iterdir()) == []


def test_error_distribution(tmp_path):
    rng = np.random.default_rng(3)
    before, after = rng.gamma(4, 0.1, 400), rng.gamma(4, 0.005, 400)
    assert_png(figures.error_distribution(before, after, unit="mm", title="Fig. 7", path=tmp_path / "d.png"), (800, 250))
    # different lengths, a single pose, custom labels
    assert_png(figures.error_distribution(before[:10], np.array([0.01]), unit="deg", title="t", path=tmp_path / "e.png", labels=("frames", "hybrid")))
    with pytest.raises(ArmcalError, match="1-D"):
        figures.error_distribution(np.ones((5, 3)), after, unit="mm", title="t", path=tmp_path / "f.png")
    with pytest.raises(ArmcalError, match="two labels"):
        figures.error_distribution(before, after, unit="mm", title="t", path=tmp_path / "f.png", labels=("a",))
    with pytest.raises(ArmcalError, match="non-negative"):
        figures.error_distribution(before, -after, unit="mm", title="t", path=tmp_path / "f.png")


def test_training_curves(tmp_path):
    assert_png(figures.training_curves(_history(), tmp_path / "t.png"), (800, 250))
    assert_png(figures.training_curves(_history(("position",)), tmp_path / "one.png", title="position only"))
    # no validation losses, and a loss that is not positive (linear axis)
    h = _history(("joint",), val=False)
    h["stages"][0]["train"][0] = 0.0
    h["stages"][0]["best_epoch"] = None
    assert_png(figures.training_curves(h, tmp_path / "noval.png"))


def test_training_curves_rejects_empty_histories(tmp_path):
    with pytest.raises(ArmcalError, match="no stages"):
        figures.training_curves({"stages": []}, tmp_path / "t.png")
    with pytest.raises(ArmcalError, match="no training losses"):
        figures.training_curves({"stages": [{"name": "position", "train": [], "val": []}]}, tmp_path / "t.png")
    with pytest.raises(ArmcalError, match="training history"):
        figures.training_curves([], tmp_path / "t.png")
    with pytest.raises(ArmcalError, match="no stages"):
        figures.training_curves_comparison({"hybrid": {"stages": []}}, tmp_path / "c.png")
    assert list(tmp_path.iterdir()) == []


def test_training_curves_comparison(tmp_path):
    hist = {"hybrid": _history(), "coupled": _history(("joint",)), "dnn": _history(val=False)}
    assert_png(figures.training_curves_comparison(hist, tmp_path / "c.png", stage="position"))
    assert_png(figures.training_curves_comparison({"hybrid": _history()}, tmp_path / "one.png", stage="orientation"))
    with pytest.raises(ArmcalError, match="no stage named 'velocity'.*'position', 'orientation'"):
        figures.training_curves_comparison({"hybrid": _history()}, tmp_path / "x.png", stage="velocity")
    with pytest.raises(ArmcalError, match="non-empty dict"):
        figures.training_curves_comparison({}, tmp_path / "x.png")


def test_lr_objective_plot(tmp_path):
    rng = np.random.default_rng(4)
    n = 30
    df = pd.DataFrame({"number": np.arange(n), "lr_pos": 10 ** rng.uniform(-5, -3, n), "lr_rot": 10 ** rng.uniform(-5, -3, n), "value": rng.uniform(0.02, 0.2, n)})
    df.loc[3, "value"] = np.nan  # a failed trial is skipped
    assert_png(figures.lr_objective_plot(df, tmp_path / "lr.png"), (500, 400))
    assert_png(figures.lr_objective_plot(df[["lr_pos", "lr_rot", "value"]].iloc[:1], tmp_path / "one.png"))
    with pytest.raises(ArmcalError, match=r"lacks columns \['value'\]"):
        figures.lr_objective_plot(df.drop(columns="value"), tmp_path / "x.png")
    with pytest.raises(ArmcalError, match="no trial"):
        figures.lr_objective_plot(df.assign(value=np.nan), tmp_path / "x.png")
    with pytest.raises(ArmcalError, match="positive"):
        figures.lr_objective_plot(df.assign(lr_pos=0.0), tmp_path / "x.png")
    with pytest.raises(ArmcalError, match="DataFrame"):
        figures.lr_objective_plot({"lr_pos": [1e-3]}, tmp_path / "x.png")


def test_worst_poses_plot(tmp_path):
    e = np.random.default_rng(5).gamma(3, 0.01, 200)
    assert_png(figures.worst_poses_plot(e, tmp_path / "w.png", unit="mm", k=15))
    assert_png(figures.worst_poses_plot(e[:3], tmp_path / "w3.png", unit="deg", k=10, labels=["a", "b", "c"]))
    with pytest.raises(ArmcalError, match="labels"):
        figures.worst_poses_plot(e, tmp_path / "x.png", unit="mm", labels=["a"])
    with pytest.raises(ArmcalError, match="k must"):
        figures.worst_poses_plot(e, tmp_path / "x.png", unit="mm", k=0)


def test_overwrites_an_existing_file(tmp_path):
    p = tmp_path / "v.png"
    p.write_bytes(b"old")
    figures.violin_plot({"a": [0.1, 0.2, 0.3]}, unit="mm", title="t", path=p)
    assert_png(p)
