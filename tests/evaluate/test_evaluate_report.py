"""Plots and the self-contained HTML report (the browser test needs headless Chromium)."""

import re
import shutil
import subprocess

import matplotlib.image as mpimg
import numpy as np
import pytest

from ampc.evaluate import (
    REPORT_TABLE1, metrics_tables, plot_rmse_by_iteration, plot_state_comparison, write_report,
)
from ampc.plants import make_bicycle
from ampc.sim import Rollout

METRICS = {
    "plant": "bicycle",
    "evaluation": {"episodes": {"inside": 2, "outside": 2}, "steps": 5, "seed": 0},
    "mpc": {r: {"success_rate": 1.0} for r in ("inside", "outside")},
    "policy": {r: {"rmse_policy_states": 0.25, "rmse_expert_states": 0.1, "success_rate": 0.5,
                   "state_rmse": {"y": 0.1, "v": 0.2, "theta": 0.3, "gamma": None},
                   "cost_ratio": {"median": 1.1, "p95": 2.0}} for r in ("inside", "outside")},
    "time_per_step_s": {"mpc": {"median": 2e-3, "p95": 3e-3}, "policy": {"median": 1e-5, "p95": 2e-5},
                        "speedup_median": 200.0},
}


@pytest.fixture
def figures(tmp_path):
    plant = make_bicycle()
    t = np.linspace(0, 1, 31)[:, None]
    mpc = np.hstack([2 * (1 - t), -(1 - t), 0.5 * (1 - t) ** 2, 0 * t])
    pol = mpc + 0.05 * np.sin(10 * t)
    ro = Rollout(states=np.stack([mpc, pol]), controls=np.zeros((2, 30, 2)))
    f1 = plot_state_comparison(plant, ro, pol, tmp_path / "states_inside.png", "inside")
    f2 = plot_state_comparison(plant, mpc, np.full_like(pol, np.nan), tmp_path / "states_nan.png", "nan policy")
    f3 = plot_rmse_by_iteration(
        [0, 2, 4, 6, 8, 10],
        {"mean of 3 seeds": np.array([[0.3, 0.4, 0.25, 0.25, 0.24, 0.23]] * 3) + 0.01 * np.arange(3)[:, None],
         "band": {"values": [0.5, 0.4, 0.3, 0.3, 0.3, 0.3], "spread": [0.05] * 6}, "plain": [0.6] * 6},
        tmp_path / "rmse.png", reference=REPORT_TABLE1)
    return [f1, f2, f3]


def test_plots_are_pngs(figures):
    for f in figures:
        img = mpimg.imread(f)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300


def test_report_is_self_contained(tmp_path, figures):
    tables = metrics_tables(METRICS)
    assert [len(t[2]) for t in tables] == [2, 2, 2, 3]
    out = write_report(tmp_path / "run", title="demo <run>", config_toml_text='name = "a<b>"',
                       metrics=METRICS, figures=[figures[0], (figures[2], "RMSE per iteration")])
    text = out.read_text()
    assert out.name == "report.html"
    assert text.count('src="data:image/png;base64,') == 2
    assert not re.search(r'(src|href)\s*=\s*["\'](https?:|//|file:)', text)
    assert "<link" not in text and "@import" not in text
    assert "demo &lt;run&gt;" in text and "a&lt;b&gt;" in text
    assert "0.25" in text and "200" in text and "\u2013" in text  # None shown as a dash
    several = write_report(tmp_path / "multi", title="reproduce", config_toml_text="", figures=[],
                           metrics=[("Experiment A", ["x", "y"], [[1, 0.5]]), ("Experiment B", ["z"], [["ok"]])],
                           extra_html="<p id='extra'>note</p>")
    text = several.read_text()
    assert "Experiment A" in text and "Experiment B" in text and "<p id='extra'>note</p>" in text


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.browser
def test_report_renders_in_headless_chromium(tmp_path, figures):
    exe = _chromium()
    if exe is None:
        pytest.skip("headless Chromium is not installed")
    out = write_report(tmp_path, title="browser check", config_toml_text="a = 1", metrics=METRICS,
                       figures=figures)
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(flags + ["--dump-dom", out.as_uri()], capture_output=True, text=True, timeout=120)
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stderr[-2000:]
    assert 'data-images="3"' in body.group(0) and 'data-images-loaded="3"' in body.group(0), body.group(0)
    shot = tmp_path / "shot.png"
    subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1200,1600", out.as_uri()],
                   capture_output=True, timeout=120)
    img = mpimg.imread(shot)
    assert img.shape[:2] == (1600, 1200) and img[..., :3].std() > 0.05  # not a blank page
