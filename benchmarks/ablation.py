"""The ablation that decides the "ours" planner setup: ``python -m benchmarks.ablation --help``.

From all the extensions (``agents.planning.setup.ALL``), each removed alone (``without``), and from
``"paper"``, each added alone (``with_extension``), for vanilla MPPI and HOLO-MPPI on the benchmark's
paired episodes. Each row is one ``benchmarks.evaluate`` run into ``<out>/<method>_<row>`` (resumed
like any run); the report gives each row's success and its paired difference from its reference
(all extensions, or "paper") with the 95% bootstrap interval over episodes (``benchmarks.compare``), and a
figure of those differences.

The rule, decided before the rows ran: an extension whose removal from all of them costs nothing
measurable leaves "ours" (``agents.planning.setup.LEFT_OUT`` records it, the report checks it): for
both methods the success interval is not below zero and the mean loss under ``--negligible`` (0.5)
points (a gain is no cost), and the mean control effort and comfort rise by less than ``--worse``
(10%): two extensions exist for those metrics, not for success.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from agents.cli import option, parse_config
from agents.provenance import command_line, relative_path
from agents.planning.setup import ALL, EXTENSIONS, LEFT_OUT, PAPER, with_extension, without
from benchmarks import evaluate
from benchmarks.compare import method_difference
from benchmarks.records import DEFAULT_COST, read_log, read_sessions, write_report

# the row folder of each extension (short, stable: folders of earlier runs keep their names)
SLUGS = {"lane prediction": "lanes", "goal-lane term": "goal_lane", "road distance": "road_distance",
         "brake samples": "brake", "meta-action samples": "meta_samples", "goal branch at forks": "goal_branch",
         "control rate weight": "rate", "bounded g": "max_speedup"}
METHOD_SLUGS = {"MPPI": "mppi", "HOLO-MPPI": "holo"}


def rows() -> dict[str, tuple[str, object]]:
    """``{row folder suffix: (label, PlannerSetup)}`` of the whole ablation, references first."""
    table = {"all": ("all extensions", ALL), "paper": ("paper", PAPER)}
    table.update({f"no_{SLUGS[e]}": (f"all without {e}", without(e, ALL)) for e in EXTENSIONS})
    table.update({f"paper_{SLUGS[e]}": (f"paper + {e}", with_extension(e)) for e in EXTENSIONS})
    return table


def run_row(method: str, suffix: str, args) -> None:
    """One row: ``benchmarks.evaluate`` with the row's setup as the paper's plus overrides."""
    label, setup = rows()[suffix]
    models = ["--prior", *args.prior, "--world-model", args.world_model] if method == "HOLO-MPPI" else []
    overrides = setup.overrides()
    argv = ["--methods", method, *models, "--setup", "paper", *(["--set", *overrides] if overrides else []),
            "--name", label,
            "--episodes", str(args.episodes), "--seed", str(args.seed), "--workers", str(args.workers),
            "--out", str(args.out / f"{METHOD_SLUGS[method]}_{suffix}")]
    print(f"== {method}, {label}: {command_line('benchmarks.evaluate', argv)}", file=sys.stderr)
    evaluate.main(argv)


def row_records(out: Path, method: str, suffix: str) -> list[dict]:
    """The row's records, each labelled by the row (its ``method`` the row's suffix, its cost the default
    setting: rows run before the named setups wrote their cost fields into it)."""
    folder = out / f"{METHOD_SLUGS[method]}_{suffix}"
    records = [r for r in read_log(folder / "episodes.jsonl") if r["method"] == method]
    if len({r.get("settings", "") for r in records}) > 1:
        raise ValueError(f"{folder} holds {method} episodes of several settings: move the stale ones away")
    return [{**r, "method": suffix, "setup": "", "cost": DEFAULT_COST} for r in records]


def differences(out: Path, method: str) -> dict[str, dict]:
    """``{row suffix: method_difference of the row against its reference}`` for the rows present."""
    result = {}
    references = {reference: row_records(out, method, reference) for reference in ("all", "paper")}
    for suffix in rows():
        if suffix in ("all", "paper"):
            continue
        reference = "all" if suffix.startswith("no_") else "paper"
        if len(row_records(out, method, suffix)) < len(references[reference]):
            continue  # a row still running: no difference until it drove every episode of its reference
        mine = row_records(out, method, suffix)
        if not mine or not references[reference]:
            continue
        try:
            result[suffix] = method_difference(references[reference] + mine, reference, suffix)
        except ValueError:
            continue
    return result


def control_change(out: Path, method: str, suffix: str, reference: str) -> dict[str, float]:
    """``{"effort", "comfort"}``: the row's mean over the episodes both drove relative to the reference's, minus 1."""
    ours = {(r["scenario"], r["episode"]): r for r in row_records(out, method, reference)}
    mine = {(r["scenario"], r["episode"]): r for r in row_records(out, method, suffix)}
    common = sorted(set(ours) & set(mine))
    if not common:
        return {}
    return {k: sum(mine[e][k] for e in common) / max(1e-9, sum(ours[e][k] for e in common)) - 1
            for k in ("effort", "comfort")}


def verdicts(out: Path, found: dict[str, dict[str, dict]], negligible: float, worse: float) -> dict[str, str]:
    """``{extension: "kept (...)" | "leaves ours" | "not measured for every method"}`` by the module's rule."""
    verdict = {}
    for extension in EXTENSIONS:
        suffix = f"no_{SLUGS[extension]}"
        measured = {m: found[m][suffix]["overall"] for m in found if "overall" in found[m].get(suffix, {})}
        reasons = []
        for method, d in measured.items():
            if d["ci_episodes"][1] < 0 or -d["difference"] >= negligible:  # a loss; a gain is no cost
                reasons.append(f"{method} success")
            reasons += [f"{method} {k} +{100 * v:.0f}%" for k, v in control_change(out, method, suffix, "all").items()
                        if v >= worse]
        if not reasons and len(measured) < len(found):  # a cost for one method keeps it; none needs them all
            verdict[extension] = "not measured for every method"
            continue
        verdict[extension] = f"kept ({', '.join(reasons)})" if reasons else "leaves ours"
        if (extension in LEFT_OUT) != (verdict[extension] == "leaves ours"):
            verdict[extension] += (" (**ours still has it**: update agents.planning.setup.LEFT_OUT)"
                                   if extension not in LEFT_OUT else " (**left out of ours, but this says keep**)")
    return verdict


def render(out: Path, methods: list[str], negligible: float, worse: float, command: str, episodes: int = 100,
           seed: int = 200_000, priors: tuple[str, ...] = ("models/prior_dagger.zip",)) -> str:
    found = {m: differences(out, m) for m in methods}
    labels = rows()
    lines = ["# Ablation of the planner setups", "", f"- Command: `{command}`",
             f"- Each row: one `benchmarks.evaluate` run of paired episodes (seeds from {seed}, {episodes} per "
             f"scenario), HOLO-MPPI with the prior(s) {', '.join(f'`{p}`' for p in priors)} and vanilla MPPI with "
             "sampler seed 0; the difference is "
             "the row's success minus its reference's (all extensions for the rows without one, \"paper\" for the "
             "rows with one added), on the episodes both drove, with the 95% percentile-bootstrap interval over "
             "episodes (`benchmarks.compare.method_difference`, 10,000 resamples).",
             f"- Rule (decided before the rows ran): an extension whose removal costs nothing measurable leaves \"ours\": "
             f"for both methods the success interval is not below zero and the mean loss is under {negligible:g} points "
             "(a gain is no cost), and the mean control effort and comfort (the paper's other two metrics) rise by "
             f"less than {100 * worse:.0f}%.",
             ""]
    for method in methods:
        lines += [f"## {method}", "", "| row | episodes | success (%) | S | M | R | I | effort | comfort | "
                  "difference | 95% CI |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for suffix, (label, _) in labels.items():
            records = row_records(out, method, suffix)
            if not records:
                continue
            per = {s: 100 * sum(r["success"] for r in records if r["scenario"] == s) /
                   max(1, sum(r["scenario"] == s for r in records)) for s in ("straight", "merge", "roundabout",
                                                                           "intersection")}
            overall = 100 * sum(r["success"] for r in records) / len(records)
            d = found[method].get(suffix, {}).get("overall")
            diff = f"{d['difference']:+.1f} | [{d['ci_episodes'][0]:+.1f}, {d['ci_episodes'][1]:+.1f}]" if d \
                else " | "
            effort, comfort = (sum(r[k] for r in records) / len(records) for k in ("effort", "comfort"))
            lines.append(f"| {label} | {len(records)} | {overall:.1f} | " + " | ".join(f"{v:.0f}" for v in per.values())
                         + f" | {effort:.2f} | {comfort:.2f} | {diff} |")
        lines.append("")
    lines += ["## Verdicts", "", "| extension | removed from all | added to paper | verdict |", "|---|---|---|---|"]
    for extension, verdict in verdicts(out, found, negligible, worse).items():
        cells = []
        for prefix in ("no_", "paper_"):
            texts = [f"{m} {d['difference']:+.1f} [{d['ci_episodes'][0]:+.1f}, {d['ci_episodes'][1]:+.1f}]"
                     for m in methods if (d := found[m].get(prefix + SLUGS[extension], {}).get("overall"))]
            cells.append("; ".join(texts) or "not run")
        lines.append(f"| {extension} | {cells[0]} | {cells[1]} | {verdict} |")
    lines += ["", "## The runs", "", "One `benchmarks.evaluate` run per row (`python -m benchmarks.ablation` starts them; each "
              "folder's `sessions.jsonl` holds its command lines):", "",
              "| method | row | folder | episodes | wall time (min) | commit | CPU |", "|---|---|---|---:|---:|---|---|"]
    notes = []
    for method in methods:
        for suffix in labels:
            folder = out / f"{METHOD_SLUGS[method]}_{suffix}"
            if sessions := read_sessions(folder):
                commits = ", ".join(dict.fromkeys(f"`{s['commit']}`" for s in sessions))
                cpus = ", ".join(dict.fromkeys(s["cpu"] for s in sessions))
                lines.append(f"| {method} | {labels[suffix][0]} | `{relative_path(folder)}` | "
                             f"{sum(s['episodes_run'] for s in sessions)} | "
                             f"{sum(s['wall_time_s'] for s in sessions) / 60:.1f} | {commits} | {cpus} |")
            if (folder / "NOTES.md").exists():
                notes.append(f"- `{relative_path(folder)}`: {(folder / 'NOTES.md').read_text().strip()}")
    lines += ["", *notes] if notes else []
    return "\n".join(lines) + "\n"


def plot(out: Path, methods: list[str], path: Path) -> None:
    """Horizontal bars of every row's difference from its reference, with its 95% interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = {m: differences(out, m) for m in methods}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, prefix, title in zip(axes, ("no_", "paper_"), ("removed from all", "added to paper")):
        names = list(EXTENSIONS)
        for offset, (method, colour) in zip((-0.18, 0.18), zip(methods, ("tab:gray", "tab:blue"))):
            for i, extension in enumerate(names):
                d = found[method].get(prefix + SLUGS[extension], {}).get("overall")
                if d is None:
                    continue
                low, high = d["ci_episodes"]
                ax.barh(i + offset, d["difference"], height=0.34, color=colour,
                        xerr=[[d["difference"] - low], [high - d["difference"]]], capsize=2,
                        label=method if i == 0 or not ax.get_legend_handles_labels()[1].count(method) else None)
        ax.axvline(0, color="black", linewidth=0.8)
        ax.set_yticks(range(len(names)), names)
        ax.set_title(f"one extension {title}")
        ax.set_xlabel("success difference (points), 95% CI")
        handles, labels = ax.get_legend_handles_labels()
        unique = dict(zip(labels, handles))
        if unique:
            ax.legend(unique.values(), unique.keys(), fontsize=8)
        else:
            ax.text(0.5, 0.5, "not run yet", transform=ax.transAxes, ha="center", color="gray")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass(frozen=True)
class AblationOptions:
    """The command line of ``benchmarks.ablation``."""

    methods: tuple[str, ...] = option(("MPPI", "HOLO-MPPI"), choices=list(METHOD_SLUGS), nargs="+")  # the methods ablated
    rows: tuple[str, ...] | None = option(None, choices=list(rows()), nargs="+")
    """the rows to run (default: all); the report renders every row present"""
    prior: tuple[str, ...] = option(("models/prior_dagger.zip",), nargs="+")  # HOLO-MPPI's prior(s)
    world_model: str = "models/world_model.pt"  # HOLO-MPPI's world model
    episodes: int = option(100, low=1, high=1000)  # per scenario
    seed: int = option(evaluate.DEFAULT_SEED, low=0, high=2**31)  # the episode seeds' base (benchmarks.evaluate --seed)
    workers: int = option(1, low=1, high=4096)  # worker processes of each row's evaluation
    negligible: float = 0.5  # [points] the rule's mean loss of success
    worse: float = 0.1  # the rule's relative rise of effort or comfort
    report_only: bool = False  # render the rows present, run nothing
    out: Path = Path("runs/ablation")  # the rows' evaluation folders
    report: Path = Path("benchmarks/results/ablation.md")  # the report
    figure: Path = Path("docs/images/ablation.png")  # the figure of the differences


def main(argv=None) -> None:
    args, _ = parse_config(AblationOptions, argv, __doc__)
    if not args.report_only:
        for suffix in args.rows or list(rows()):
            for method in args.methods:
                runs = len(args.prior) if method == "HOLO-MPPI" else 1
                if len(row_records(args.out, method, suffix)) >= 4 * args.episodes * runs:
                    continue  # done (perhaps by an earlier form of the command line: its folder keeps its name)
                run_row(method, suffix, args)
    command = command_line("benchmarks.ablation", argv)
    text = render(args.out, args.methods, args.negligible, args.worse, command, args.episodes, args.seed,
                  tuple(args.prior))
    write_report(text, args.report, echo=False)
    plot(args.out, args.methods, args.figure)
    print(text)


if __name__ == "__main__":
    main()
