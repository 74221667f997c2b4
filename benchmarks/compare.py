"""Two evaluation runs on the same paired episodes, side by side: ``python -m benchmarks.compare --help``.

For every method (and model) present in both runs, on the episodes both ran (matched by
scenario, episode index and seed, at one cost setting): success per scenario and overall in each
run, the difference, and the paired test of it: the episodes that only run B solved (``won``)
and only run A solved (``lost``), with the exact two-sided McNemar p-value (a binomial test of
``won`` against ``won + lost`` at 1/2), which is the right test for the same episodes driven
twice. Effort and comfort are mean ± std over episodes, as in Table I.

Typical use: one setting changed between two ``benchmarks.evaluate`` runs (``--simulation-frequency``,
a new world model), everything else equal.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from benchmarks.records import DEFAULT_COST, at_cost, read_log, run_id

SCENARIO_ORDER = ("straight", "merge", "roundabout", "intersection")


def mcnemar_p(won: int, lost: int) -> float:
    """Exact two-sided McNemar p-value: ``P(|X - n/2| >= |won - n/2|)``, ``X ~ Binomial(n, 1/2)``, ``n = won + lost``."""
    n = won + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(0, min(won, lost) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired(records_a: list[dict], records_b: list[dict], cost: str = DEFAULT_COST) -> dict[tuple[str, str], tuple[dict, dict]]:
    """``{(method, run_id): ({episode: record_a}, {episode: record_b})}`` over the episodes both runs have,
    an episode keyed by ``(scenario, episode, seed)``."""
    def index(records):
        out: dict[tuple[str, str], dict] = {}
        for r in at_cost(records, cost):
            out.setdefault((r["method"], run_id(r)), {})[(r["scenario"], r["episode"], r["seed"])] = r
        return out

    a, b = index(records_a), index(records_b)
    result = {}
    for key in a.keys() & b.keys():
        common = a[key].keys() & b[key].keys()
        if common:
            result[key] = ({e: a[key][e] for e in common}, {e: b[key][e] for e in common})
    return result


def comparison_table(records_a: list[dict], records_b: list[dict], labels: tuple[str, str] = ("A", "B"),
                     cost: str = DEFAULT_COST) -> str:
    """The markdown table of the module docstring, one row per method, model and scenario (and overall)."""
    la, lb = labels
    lines = [f"| method | model | scenario | episodes | success {la} (%) | success {lb} (%) | {lb} - {la} | "
             f"won / lost | McNemar p | effort {la} | effort {lb} | comfort {la} | comfort {lb} |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (method, model), (a, b) in sorted(paired(records_a, records_b, cost).items()):
        scenarios = [s for s in SCENARIO_ORDER if any(e[0] == s for e in a)]
        for scenario in scenarios + ["overall"]:
            keys = sorted(e for e in a if scenario in ("overall", e[0]))
            sa = np.array([a[e]["success"] for e in keys], dtype=bool)
            sb = np.array([b[e]["success"] for e in keys], dtype=bool)
            won, lost = int((sb & ~sa).sum()), int((sa & ~sb).sum())

            def stat(side, name):
                values = np.array([side[e][name] for e in keys], dtype=float)
                return f"{values.mean():.2f} ± {values.std(ddof=1) if len(values) > 1 else 0.0:.2f}"

            name = f"**{scenario}**" if scenario == "overall" else scenario
            lines.append(f"| {method} | {Path(model).name if model else '-'} | {name} | {len(keys)} | "
                         f"{100 * sa.mean():.1f} | {100 * sb.mean():.1f} | {100 * (sb.mean() - sa.mean()):+.1f} | "
                         f"{won} / {lost} | {mcnemar_p(won, lost):.3g} | {stat(a, 'effort')} | {stat(b, 'effort')} | "
                         f"{stat(a, 'comfort')} | {stat(b, 'comfort')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from benchmarks.evaluate import report_header

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path, help="--out folder of the first benchmarks.evaluate run")
    parser.add_argument("run_b", type=Path, help="--out folder of the second run")
    parser.add_argument("--labels", nargs=2, default=None, help="column labels of the two runs (default: folder names)")
    parser.add_argument("--cost", default=DEFAULT_COST, help="terminal-cost setting of the MPPI methods")
    parser.add_argument("--title", default="Two runs on paired episodes", help="heading of the report")
    parser.add_argument("--report", type=Path, default=None, help="also write the report here")
    args = parser.parse_args(argv)
    logs = [args.run_a / "episodes.jsonl", args.run_b / "episodes.jsonl"]
    for log in logs:
        if not log.exists():
            parser.error(f"{log} does not exist: pass the --out folder of a benchmarks.evaluate run")
    labels = tuple(args.labels or (args.run_a.name, args.run_b.name))
    table = comparison_table(read_log(logs[0]), read_log(logs[1]), labels, args.cost)
    command = shlex.join(sys.argv[1:] if argv is None else argv)
    report = [f"# {args.title}", "", f"- Command: `python -m benchmarks.compare {command}`"]
    for label, run in zip(labels, (args.run_a, args.run_b)):
        header = report_header(run).replace("# Paired evaluation (the paper's Table I layout)", "").strip()
        report += ["", f"## Run {label} (`{run}`)", "", header]
    report += ["", "## Comparison", "", table,
               "*Success: goal reached without collision or leaving the road, on the episodes both runs drove "
               "(same seeds, so the same initial scenes). won / lost: episodes only the second / only the first "
               "run solved; McNemar p: exact two-sided test of won against lost. Effort, comfort: mean ± std "
               "over episodes.*", ""]
    text = "\n".join(report)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
