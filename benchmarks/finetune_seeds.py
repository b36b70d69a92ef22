"""Benchmark table: ``ampc validate`` results of several controllers on the same starts, paired
start by start with the MPC's, and the wall times of the runs that made them.

Run from the repository root, after the validations (``ampc validate --policy P --samples 1000
--region {inside | outside} --out runs/val/NAME-{inside | outside}``, the MPC's as ``runs/val/mpc-*``)::

    python -m benchmarks.finetune_seeds --entry dagger-s0=runs/val/dagger@runs/bicycle-50k \\
        --entry finetune-s0=runs/val/finetune@runs/bicycle-finetune

Each ``--entry NAME=PREFIX[@RUN]`` reads ``PREFIX-inside/validation.json`` and
``PREFIX-outside/validation.json`` (with their ``episodes.parquet``) and, with ``@RUN``, the
run folder's ``wall_time.json`` (its whole wall time) and ``metrics.json`` (``finetune_seconds``
of a fine-tuning run); ``@RUN`` may instead be the JSON of ``benchmarks/finetune.py``.  Every
validation must share the MPC's plant, seed, steps and sample count
(the same starts); each is compared with the MPC's on those starts: the starts it fails where
the MPC succeeds, and the reverse, and the closed-loop cost ratio per start (median, p95) and of
the summed costs.  Nothing is simulated here.

Output: a Rich table and ``benchmarks/results/finetune_seeds.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks._common import Run, console, parser, table

REGIONS = ("inside", "outside")


def region_row(folder: Path, mpc: Path) -> dict:
    """One validation's numbers, paired start by start with the MPC's validation of the same starts
    (:func:`ampc.evaluate.validation.compare_validations`)."""
    from ampc.evaluate.validation import compare_validations, read_validation

    v, episodes = read_validation(folder)
    ref, ref_episodes = read_validation(mpc)
    paired = compare_validations(v, episodes, ref, ref_episodes)
    return {"samples": v["samples"], "successes": v["successes"], "success_rate": v["success_rate"],
            "unholdable": v.get("unholdable"), "success_rate_holdable": v.get("success_rate_holdable"),
            "clopper_pearson_lower_bound": v["clopper_pearson_lower_bound"], "failures": v["failures"],
            "fails_where_mpc_succeeds": paired["lost"], "succeeds_where_mpc_fails": paired["gained"],
            "cost_ratio": paired.get("cost_ratio"), "cost_with_penalty_ratio": paired.get("cost_with_penalty_ratio"),
            "closed_loop_cost": v.get("closed_loop_cost"),
            "constraint_violations": v.get("constraint_violations"),
            "validation_seconds": v.get("seconds"), "experiment": v.get("experiment"),
            "policy": v.get("policy"), "folder": str(folder)}


def run_times(run: Path) -> dict:
    """A run folder's wall time (``wall_time.json``) and, of a fine-tuning run, its fine-tuning's;
    or, given ``benchmarks/finetune.py``'s JSON, its wall time and each fine-tuning's."""
    out: dict = {"run": str(run)}
    if run.suffix == ".json":
        bench = json.loads(run.read_text())
        out["wall_seconds"] = round(bench["total_runtime_s"], 1)
        out["finetune_seconds"] = {name: log["seconds"] for name, log in bench.get("finetune", {}).items()}
        return out
    wall = run / "wall_time.json"
    if wall.is_file():
        out["wall_seconds"] = json.loads(wall.read_text())["seconds"]
    metrics = run / "metrics.json"
    if metrics.is_file():
        info = json.loads(metrics.read_text()).get("run", {})
        for key in ("finetune_seconds", "dpc_seconds", "labels"):
            if key in info:
                out[key] = info[key]
    return out


def _ratios(row: dict, key: str = "cost_ratio") -> str:
    r = row.get(key) or {}
    return "-" if r.get("median") is None else f"{r['median']:.4f} / {r['p95']:.4f} / {r['sum']:.4f}"


def _outside(row: dict) -> object:
    return (row.get("constraint_violations") or {}).get("episodes_outside_box", "-")


def main(argv: list[str] | None = None) -> None:
    p = parser(__doc__, "(no effect: nothing is simulated)")
    p.add_argument("--mpc", type=Path, default=Path("runs/val/mpc"), help="prefix of the MPC's validations")
    p.add_argument("--entry", action="append", default=[], metavar="NAME=PREFIX[@RUN]",
                   help="a controller's validations (PREFIX-inside, PREFIX-outside) and its run folder")
    p.add_argument("--markdown", type=Path, default=None,
                   help="also write the table as Markdown to this file (for docs/results/)")
    args = p.parse_args(argv)
    run = Run("finetune_seeds", args.results_dir)
    mpc = {r: Path(f"{args.mpc}-{r}") for r in REGIONS}
    rows = {"mpc": {r: region_row(mpc[r], mpc[r]) for r in REGIONS}}
    for spec in args.entry:
        name, _, rest = spec.partition("=")
        prefix, _, run_dir = rest.partition("@")
        rows[name] = {r: region_row(Path(f"{prefix}-{r}"), mpc[r]) for r in REGIONS}
        if run_dir:
            rows[name]["times"] = run_times(Path(run_dir))

    def show(results: dict) -> None:
        body = []
        for name, by in results["rows"].items():
            times = by.get("times", {})
            tuned = times.get("finetune_seconds", "-")
            tuned = round(sum(tuned.values()), 1) if isinstance(tuned, dict) else tuned
            i, o = by["inside"], by["outside"]
            held = f" ({i['success_rate_holdable']:.3f})" if i.get("success_rate_holdable") is not None else ""
            body.append([name, f"{i['successes']}{held}", f"{i['fails_where_mpc_succeeds']} / {i['succeeds_where_mpc_fails']}",
                         _ratios(i), _ratios(i, "cost_with_penalty_ratio"), _outside(i), o["successes"],
                         f"{o['fails_where_mpc_succeeds']} / {o['succeeds_where_mpc_fails']}", _ratios(o),
                         _ratios(o, "cost_with_penalty_ratio"), _outside(o),
                         times.get("wall_seconds", "-"), tuned])
        console().print(table(f"ampc validate on {results['rows']['mpc']['inside']['samples']} starts per region",
                              ["controller", "inside successes (holdable)", "lost / gained vs MPC",
                               "cost ratio median / p95 / sums", "with penalties", "episodes outside B",
                               "outside successes", "lost / gained vs MPC", "cost ratio median / p95 / sums",
                               "with penalties", "episodes outside B", "run wall s", "fine-tuning s"], body))

    run.finish({"settings": {"mpc": str(args.mpc), "entries": args.entry}, "rows": rows}, show)
    if args.markdown is not None:
        args.markdown.write_text(markdown(rows))
        print(f"wrote {args.markdown}")


def markdown(rows: dict) -> str:
    """The table as Markdown: per region the successes, the starts lost and gained against the MPC,
    the per-start cost ratio (median / p95 / of the sums), the same with the OCP's soft penalties,
    and the episodes that were outside B after entering it."""
    head = ("| controller | inside successes (holdable) | lost / gained | cost ratio | with penalties | outside B "
            "| outside successes | lost / gained | cost ratio | with penalties | outside B |")
    lines = [head, "|" + "---|" * 11]
    for name, by in rows.items():
        cells = [name]
        for region in REGIONS:
            r = by[region]
            held = f" ({r['success_rate_holdable']:.3f})" if r.get("success_rate_holdable") is not None else ""
            cells += [f"{r['successes']}{held}", f"{r['fails_where_mpc_succeeds']} / {r['succeeds_where_mpc_fails']}",
                      _ratios(r), _ratios(r, "cost_with_penalty_ratio"), str(_outside(r))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    from ampc.errors import AmpcError

    try:
        main()
    except AmpcError as exc:  # a missing or mismatched validation: one line, no traceback
        sys.exit(f"error: {exc}")
