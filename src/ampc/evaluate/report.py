"""A self-contained ``report.html``: configuration, metric tables and figures in one file.

Figures are embedded as base64 ``data:`` URIs and the style sheet is inline, so the file shows
the same anywhere, offline.  A small inline script records on ``<body>`` how many images were
decoded (``data-images-loaded``) out of how many there are (``data-images``), for headless checks.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path
from typing import Sequence, Union

import ampc

#: A table: (caption, header, rows).
Table = tuple[str, Sequence[str], Sequence[Sequence[object]]]

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2rem auto;max-width:70rem;
padding:0 1rem;color:#1d2430;line-height:1.45}
h1{font-size:1.6rem;border-bottom:2px solid #3b6ea5;padding-bottom:.3rem}
h2{font-size:1.2rem;margin-top:2rem;color:#2c4f78}
table{border-collapse:collapse;margin:.5rem 0 1.5rem;font-size:.9rem}
caption{text-align:left;font-weight:600;padding:.3rem 0}
th,td{border:1px solid #c9d2de;padding:.3rem .7rem;text-align:right}
th{background:#eef3f9}td:first-child,th:first-child{text-align:left}
tr:nth-child(even) td{background:#f8fafc}
pre{background:#f4f6f8;border:1px solid #d8dee6;padding:.8rem;overflow:auto;font-size:.85rem}
figure{margin:1rem 0 2rem}figure img{max-width:100%;border:1px solid #e1e6ec}
figcaption{font-size:.85rem;color:#555}footer{margin-top:3rem;font-size:.8rem;color:#777}
"""

_SCRIPT = """
function ampcCount(){var im=document.images,n=0;for(var i=0;i<im.length;i++){
if(im[i].complete&&im[i].naturalWidth>0)n++;}
document.body.setAttribute('data-images',im.length);document.body.setAttribute('data-images-loaded',n);}
ampcCount();window.addEventListener('load',ampcCount);
"""


def fmt(value: object) -> str:
    """A table cell: floats to 4 significant digits, ``None``/NaN as a dash."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "\u2013"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if value == 0 or 1e-3 <= abs(value) < 1e5:
            return f"{value:.4g}"
        return f"{value:.3e}"
    return str(value)


def _get(d: dict, *keys: str) -> object:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _episodes(indices: list | None, shown: int = 10) -> str | None:
    """A short list of episode indices for a table cell (``None`` where not checked)."""
    if indices is None:
        return None
    head = ", ".join(str(i) for i in indices[:shown])
    return head + (f" (+{len(indices) - shown} more)" if len(indices) > shown else "") if indices else "none"


def metrics_tables(metrics: dict) -> list[Table]:
    """The standard tables of one ``metrics.json``: success, RMSEs, cost ratio and timing."""
    regions = [r for r in ("inside", "outside") if r in metrics.get("policy", {})]
    pol = lambda r, *k: _get(metrics, "policy", r, *k)  # noqa: E731
    names = list(_get(metrics, "policy", regions[0], "state_rmse") or {}) if regions else []
    tables: list[Table] = [
        ("Success rate (policy beside the MPC on the same initial states; 'upper bound': the share "
         "of starts from which some control sequence stays in 1.05 x B, which no controller can beat; "
         "'on holdable': the rate over those starts; '-' where not checked)",
         ["region", "episodes", "MPC", "policy", "policy diverged", "upper bound", "MPC on holdable",
          "policy on holdable", "policy's failures on holdable starts"],
         [[r, pol(r, "episodes"), _get(metrics, "mpc", r, "success_rate"), pol(r, "success_rate"),
           pol(r, "diverged_rate"), pol(r, "success_upper_bound"),
           _get(metrics, "mpc", r, "success_rate_holdable"), pol(r, "success_rate_holdable"),
           _episodes(pol(r, "failed_holdable_episodes"))]
          for r in regions]),
        ("Control RMSE (report's formula) and state RMSE against the MPC trajectory",
         ["region", "rmse_policy_states", "rmse_expert_states", "without worst 1%"]
         + [f"state_rmse {n}" for n in names],
         [[r, pol(r, "rmse_policy_states"), pol(r, "rmse_expert_states"),
           pol(r, "rmse_policy_states_without_worst_1pct")]
          + [pol(r, "state_rmse", n) for n in names] for r in regions]),
        ("Closed-loop cost of the policy over that of the MPC",
         ["region", "median", "p95", "non-finite"],
         [[r, pol(r, "cost_ratio", "median"), pol(r, "cost_ratio", "p95"),
           pol(r, "cost_ratio", "non_finite")] for r in regions]),
    ]
    fb_regions = [r for r in ("inside", "outside") if r in metrics.get("policy_with_fallback", {})]
    if fb_regions:
        fb = lambda r, *k: _get(metrics, "policy_with_fallback", r, *k)  # noqa: E731
        reasons = list(fb(fb_regions[0], "fallback_reasons") or {})
        tables.insert(1, (
            "Policy with the MPC as fallback (safety monitor): success, and how often the MPC acted",
            ["region", "episodes", "MPC", "policy", "with fallback", "fallback rate (steps)",
             "episodes with fallback", "cost ratio (median)"] + [f"failed {n}" for n in reasons],
            [[r, fb(r, "episodes"), _get(metrics, "mpc", r, "success_rate"), pol(r, "success_rate"),
              fb(r, "success_rate"), fb(r, "fallback_rate"), fb(r, "episodes_with_fallback"),
              fb(r, "cost_ratio", "median")] + [fb(r, "fallback_reasons", n) for n in reasons]
             for r in fb_regions]))
    t = metrics.get("time_per_step_s", {})
    tables.append(("Time per control step, batch 1 [s]", ["controller", "median", "p95"],
                   [["MPC", _get(t, "mpc", "median"), _get(t, "mpc", "p95")],
                    ["policy", _get(t, "policy", "median"), _get(t, "policy", "p95")]]
                   + ([["policy with fallback", _get(t, "policy_with_fallback", "median"),
                        _get(t, "policy_with_fallback", "p95")]] if "policy_with_fallback" in t else [])
                   + [["speedup (median)", t.get("speedup_median"), None]]))
    return tables


def table_html(caption: str, header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """One HTML table, every cell escaped."""
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(fmt(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><caption>{html.escape(caption)}</caption><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def figure_html(path: str | Path, caption: str | None = None) -> str:
    """A figure with the image embedded as a data URI."""
    path = Path(path)
    mime = _MIME.get(path.suffix.lower(), "application/octet-stream")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    cap = html.escape(caption if caption is not None else path.stem.replace("_", " "))
    return (f'<figure><img src="data:{mime};base64,{data}" alt="{cap}">'
            f"<figcaption>{cap}</figcaption></figure>")


def write_report(
    run_dir: str | Path, *, title: str, config_toml_text: str,
    metrics: Union[dict, Sequence[Table]], figures: Sequence[Union[str, Path, tuple[Union[str, Path], str]]],
    extra_html: str = "", filename: str = "report.html",
) -> Path:
    """Write a self-contained HTML report into ``run_dir``.

    :param run_dir: directory of the run (created if needed).
    :param title: page title and heading.
    :param config_toml_text: the configuration as run, shown verbatim.
    :param metrics: one ``metrics.json`` dict (turned into :func:`metrics_tables`) or a list of
        ``(caption, header, rows)`` tables.
    :param figures: image files (PNG, JPEG or SVG), or ``(path, caption)`` pairs, embedded.
    :param extra_html: trusted HTML inserted after the tables (not escaped).
    :param filename: name of the file written.
    :returns: the path of the report.
    """
    tables = metrics_tables(metrics) if isinstance(metrics, dict) else list(metrics)
    figs = [figure_html(*f) if isinstance(f, tuple) else figure_html(f) for f in figures]
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<h2>Metrics</h2>", *(table_html(*t) for t in tables),
        extra_html,
        "<h2>Figures</h2>" if figs else "", *figs,
        "<h2>Configuration</h2>", f"<pre>{html.escape(config_toml_text)}</pre>",
        f"<footer>ampc {html.escape(ampc.__version__)}</footer>",
        f"<script>{_SCRIPT}</script></body></html>",
    ]
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    out = run_dir / filename
    out.write_text("\n".join(parts), encoding="utf-8")
    return out
