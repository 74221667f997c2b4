"""Two evaluation runs on the same paired episodes, side by side: ``python -m benchmarks.compare --help``.

For every method (and model) present in both runs, on the episodes both ran (matched by
scenario, episode index and seed, at one cost setting): success per scenario and overall in each
run, the difference, and the paired test of it: the episodes that only run B solved (``won``)
and only run A solved (``lost``), with the exact two-sided McNemar p-value (a binomial test of
``won`` against ``won + lost`` at 1/2), which is the right test for the same episodes driven
twice. Effort and comfort are mean ± std over episodes, as in Table I. Typical use: one setting
changed between two ``benchmarks.evaluate`` runs, everything else equal.

With ``--methods A B`` it compares two methods instead, on the episodes every run of both drove (the
records of all the folders given pooled): HOLO-MPPI over four priors against vanilla MPPI over four
sampler seeds, say. Each method's success on an episode is the share of its runs (``records.run_id``)
that solved it; the difference of the means comes with two 95% bootstrap intervals: resampling the
episodes alone (how much the scene draw moves it, the runs fixed) and resampling the episodes and
each method's runs together (what a new set of priors or sampler seeds could give as well).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import holo_env
from agents.cli import make_parser, option
from agents.provenance import command_line, relative_path
from benchmarks.records import (DEFAULT_COST, at_cost, check_report, distinct_models, read_log, report_header,
                               run_id, write_report)

SCENARIO_ORDER = holo_env.SCENARIOS + holo_env.UNSEEN_SCENARIOS  # the four, then the held-out types


def mcnemar_p(won: int, lost: int) -> float:
    """Exact two-sided McNemar p-value: ``P(|X - n/2| >= |won - n/2|)``, ``X ~ Binomial(n, 1/2)``, ``n = won + lost``."""
    n = won + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(0, min(won, lost) + 1)) / 2**n
    return min(1.0, 2 * tail)


def _one_setting_each(records: list[dict]) -> None:
    """Raise ``ValueError`` when one method's records hold more than one settings digest (two runs of
    other settings in one folder): pairing them would keep one record per episode at random."""
    by_method: dict[str, set[str]] = {}
    for r in records:
        by_method.setdefault(r["method"], set()).add(r.get("settings", ""))
    mixed = sorted(m for m, settings in by_method.items() if len(settings) > 1)
    if mixed:
        raise ValueError(f"{', '.join(mixed)}: records of several settings in one run; pass --setup")


def episode_key(record: dict) -> tuple[str, int, int]:
    """``(scenario, episode, seed)``: what makes two runs' records the same episode."""
    return record["scenario"], record["episode"], record["seed"]


def by_run(records: list[dict]) -> dict[tuple[str, str], dict[tuple, dict]]:
    """``{(method, run_id): {episode_key: record}}``."""
    out: dict[tuple[str, str], dict] = {}
    for r in records:
        out.setdefault((r["method"], run_id(r)), {})[episode_key(r)] = r
    return out


def paired(records_a: list[dict], records_b: list[dict], cost: str = DEFAULT_COST) -> dict[tuple[str, str], tuple[dict, dict]]:
    """``{(method, run_id): ({episode: record_a}, {episode: record_b})}`` over the episodes both runs have,
    an episode keyed by ``(scenario, episode, seed)``."""
    a, b = by_run(at_cost(records_a, cost)), by_run(at_cost(records_b, cost))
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


def method_difference(records: list[dict], method_a: str, method_b: str, cost: str = DEFAULT_COST,
                      draws: int = 10_000, seed: int = 0) -> dict[str, dict]:
    """Per scenario (and ``"overall"``): ``method_b``'s success minus ``method_a``'s on the episodes every
    run of both drove (a method named alone, ``"MPPI"``, or with its planner setup, ``"MPPI, ours"``),
    with 95% bootstrap intervals (percentile, ``draws`` resamples, numpy seed ``seed``).

    Returns ``{scenario: {"episodes", "runs_a", "runs_b", "success_a", "success_b", "difference",
    "ci_episodes", "ci_episodes_and_runs", "higher", "lower"}}`` in percent, where ``higher`` / ``lower``
    count the episodes on which B's share of solving runs is above / below A's.
    """
    named = [{**r, "method": name} for r in at_cost(records, cost)
             for name in (method_a, method_b) if name in (r["method"], f"{r['method']}, {r.get('setup')}")]
    for name in (method_a, method_b):
        settings = {r.get("settings", "") for r in named if r["method"] == name}
        if len(settings) > 1:
            raise ValueError(f"{name} names records of {len(settings)} different settings (digests "
                             f"{', '.join(sorted(s or '-' for s in settings))}): name its setup ('{name}, ours') or "
                             "pass --setup")
    runs = by_run(named)
    for method in (method_a, method_b):
        if not any(key[0] == method for key in runs):
            raise ValueError(f"no {method} records at cost {cost}")
    common = sorted(set.intersection(*(set(episodes) for episodes in runs.values())))
    if not common:
        raise ValueError(f"{method_a} and {method_b} share no episode at cost {cost}: nothing to compare")
    rng = np.random.default_rng(seed)
    result = {}
    scenarios = [s for s in SCENARIO_ORDER if any(k[0] == s for k in common)]
    for scenario in scenarios + (["overall"] if len(scenarios) > 1 else []):
        keys = [k for k in common if scenario in ("overall", k[0])]
        if not keys:
            continue
        # (runs, episodes) bool: whether each run of the method solved each episode
        a, b = (np.array([[bool(runs[key][k]["success"]) for k in keys] for key in sorted(runs) if key[0] == method])
                for method in (method_a, method_b))
        share_a, share_b = a.mean(axis=0), b.mean(axis=0)
        n = len(keys)
        episodes = rng.integers(0, n, size=(draws, n))
        by_episodes = share_b[episodes].mean(axis=1) - share_a[episodes].mean(axis=1)
        runs_a = rng.integers(0, len(a), size=(draws, len(a)))
        runs_b = rng.integers(0, len(b), size=(draws, len(b)))
        # draw d: the mean over its resampled runs (rows) and resampled episodes (columns)
        by_both = (b[runs_b[:, :, None], episodes[:, None, :]].mean(axis=(1, 2))
                   - a[runs_a[:, :, None], episodes[:, None, :]].mean(axis=(1, 2)))
        result[scenario] = {
            "episodes": n, "runs_a": len(a), "runs_b": len(b),
            "success_a": 100 * share_a.mean(), "success_b": 100 * share_b.mean(),
            "difference": 100 * (share_b.mean() - share_a.mean()),
            "ci_episodes": tuple(100 * np.percentile(by_episodes, [2.5, 97.5])),
            "ci_episodes_and_runs": tuple(100 * np.percentile(by_both, [2.5, 97.5])),
            "higher": int((share_b > share_a).sum()), "lower": int((share_b < share_a).sum())}
    return result


def method_table(records: list[dict], method_a: str, method_b: str, cost: str = DEFAULT_COST) -> str:
    """The markdown table of ``method_difference``, one row per scenario."""
    lines = [f"| scenario | episodes | runs {method_a} / {method_b} | success {method_a} (%) | success {method_b} (%) | "
             f"{method_b} - {method_a} | 95% CI, episodes | 95% CI, episodes and runs | episodes higher / lower |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for scenario, d in method_difference(records, method_a, method_b, cost).items():
        name = f"**{scenario}**" if scenario == "overall" else scenario
        lines.append(f"| {name} | {d['episodes']} | {d['runs_a']} / {d['runs_b']} | {d['success_a']:.1f} | "
                     f"{d['success_b']:.1f} | {d['difference']:+.1f} | "
                     f"[{d['ci_episodes'][0]:+.1f}, {d['ci_episodes'][1]:+.1f}] | "
                     f"[{d['ci_episodes_and_runs'][0]:+.1f}, {d['ci_episodes_and_runs'][1]:+.1f}] | "
                     f"{d['higher']} / {d['lower']} |")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class CompareOptions:
    """The command line of ``benchmarks.compare``."""

    runs: tuple[Path, ...] = option(positional=True, nargs="+", metavar="RUN")
    """--out folders of benchmarks.evaluate runs: two (run A, run B), or with --methods any number"""
    methods: tuple[str, str] | None = option(None, metavar=("A", "B"))
    """compare method B with method A over the pooled records of the runs"""
    labels: tuple[str, str] | None = None  # column labels of the two runs (default: folder names)
    cost: str = DEFAULT_COST  # terminal-cost setting of the MPPI methods
    setup: str | None = None
    """only the MPPI methods' records of this planner setup (e.g. ours, paper); records from before the
    named setups have none and are kept"""
    models: tuple[str, ...] | None = option(None, nargs="+")
    """only the learned methods' records of these model files (as the runs name them, e.g.
    models/prior_dagger.zip): one folder that several priors' runs wrote into; records without a model
    (vanilla MPPI, the expert) are kept"""
    title: str | None = None  # heading of the report
    report: Path | None = None  # also write the report here


def main(argv=None) -> None:
    parser = make_parser(CompareOptions, __doc__)
    args = parser.parse_args(argv)
    check_report(parser, args.report)
    logs = [run / "episodes.jsonl" for run in args.runs]
    for log in logs:
        if not log.exists():
            parser.error(f"{log} does not exist: pass the --out folder of a benchmarks.evaluate run")
    models = None if args.models is None else {Path(m).as_posix() for m in args.models}

    def selected(records):
        return [r for r in records if (args.setup is None or r.get("setup", args.setup) == args.setup)
                and (models is None or not r.get("model") or Path(r["model"]).as_posix() in models)]

    if args.methods:
        records = distinct_models(selected([r for log in logs for r in read_log(log)]))
        try:
            table = method_table(records, *args.methods, args.cost)
        except ValueError as error:
            parser.error(str(error))
        title = args.title or " against ".join(reversed(args.methods)) + " on paired episodes"
        runs = [(f"`{relative_path(run)}`", run) for run in args.runs]
        footnote = ("*Success: the mean over episodes of the share of a method's runs (priors, sampler seeds) that "
                    "solved the episode. 95% CI: percentile bootstrap of the difference, 10,000 resamples, of the "
                    "episodes alone and of the episodes and each method's runs. Episodes higher / lower: where B's "
                    "share is above / below A's.*")
    else:
        if len(args.runs) != 2:
            parser.error("pass two runs (A and B), or --methods A B to compare two methods")
        labels = tuple(args.labels or (args.runs[0].name, args.runs[1].name))
        runs_ab = [distinct_models(selected(read_log(log)), log) for log in logs]
        try:
            for records in runs_ab:
                _one_setting_each(records)
        except ValueError as error:
            parser.error(str(error))
        if not paired(*runs_ab, args.cost):
            parser.error(f"{args.runs[0]} and {args.runs[1]} share no episode of one method and model at cost "
                         f"{args.cost}: nothing to compare")
        table = comparison_table(*runs_ab, labels, args.cost)
        title = args.title or "Two runs on paired episodes"
        runs = [(f"{label} (`{relative_path(run)}`)", run) for label, run in zip(labels, args.runs)]
        footnote = ("*Success: goal reached without collision or leaving the road, on the episodes both runs drove "
                    "(same seeds, so the same initial scenes). won / lost: episodes only the second / only the first "
                    "run solved; McNemar p: exact two-sided test of won against lost. Effort, comfort: mean ± std "
                    "over episodes.*")
    report = [f"# {title}", "", f"- Command: `{command_line('benchmarks.compare', argv)}`"]
    for name, run in runs:
        header = report_header(run).replace("# Paired evaluation (the paper's Table I layout)", "").strip()
        report += ["", f"## Run {name}", "", header]
    text = "\n".join(report + ["", "## Comparison", "", table, footnote, ""])
    write_report(text, args.report)


if __name__ == "__main__":
    main()
