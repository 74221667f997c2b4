"""The tables of a ``benchmarks.evaluate`` run, from its episode records (markdown).

Rows: every method of ``benchmarks.evaluate``, with the episodes of a collapsed prior (the FHP
rule, ``collapsed_priors``) under the paper's ``FHP`` / ``FHP+MPPI`` (``labelled``). A row with
several models gives the mean over its models of each model's mean, +- the sample std over them.
"""

from __future__ import annotations

import numpy as np

import holo_env
from benchmarks.evaluate import DEFAULT_COST, METHODS, MODEL_KIND, NO_COST, PLANNING_METHODS, SWEEP, at_cost, cost_setting

COLLAPSED_LABEL = {"Prior": "FHP", "HOLO-MPPI": "FHP+MPPI"}  # the rows of the methods driven by a collapsed prior
ROWS = ("MPPI", "SAC", "Prior", "FHP", "SAC+MPPI", "FHP+MPPI", "HOLO-MPPI")  # the tables' row order
PLANNING_ROWS = (*PLANNING_METHODS, "FHP+MPPI")  # the rows with a terminal-cost setting


def over_models(rows: list[dict], value) -> tuple[float, float, int]:
    """``(mean, std, models)`` of ``value(record)``: the mean per model, then the mean and the
    sample std (0 for one model) of those over the models."""
    by_model: dict[str, list[float]] = {}
    for r in rows:
        by_model.setdefault(r.get("model", ""), []).append(float(value(r)))
    return spread([np.mean(v) for v in by_model.values()])


def spread(values: list[float]) -> tuple[float, float, int]:
    """``(mean, sample std, count)`` of per-model values (std 0 for one)."""
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0, len(values)


def mean_std(mean: float, std: float, models: int, digits: int) -> str:
    return f"{mean:.{digits}f}" if models == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def validation_success(validation: list[dict]) -> dict[str, float]:
    """Success (%) of each prior on its validation episodes."""
    return {m: 100 * np.mean([r["success"] for r in validation if r["model"] == m])
            for m in dict.fromkeys(r["model"] for r in validation)}


def collapsed_priors(validation: list[dict], ratio: float = 0.5) -> set[str]:
    """The FHP rule: the priors whose validation success is below ``ratio`` times the best prior's
    (none with fewer than two priors)."""
    rates = validation_success(validation)
    if len(rates) < 2:
        return set()
    best = max(rates.values())
    return {m for m, rate in rates.items() if rate < ratio * best}


def labelled(records: list[dict], collapsed: set[str] = frozenset()) -> list[dict]:
    """The records with ``method`` set to their table row: ``FHP`` / ``FHP+MPPI`` for the ``Prior`` /
    ``HOLO-MPPI`` episodes of a collapsed prior, the method otherwise. A relabelled record keeps its
    cost setting explicitly (``cost_setting`` infers it from the method for old records)."""
    return [{**r, "method": COLLAPSED_LABEL[r["method"]], "cost": cost_setting(r)}
            if r["method"] in COLLAPSED_LABEL and r.get("model", "") in collapsed else r for r in records]


def present_rows(records: list[dict]) -> list[str]:
    return [m for m in ROWS if any(r["method"] == m for r in records)]


def summarise(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """Table I layout: per scenario (and overall) and row (``labelled`` records), success %, effort,
    comfort, as mean ± std over the models when a row has several; the MPPI methods at
    terminal-cost setting ``cost``."""
    lines = ["| scenario | method | models | episodes | success (%) | ctrl effort | ctrl comfort |",
             "|---|---|---:|---:|---:|---:|---:|"]
    records = at_cost(records, cost)
    for scenario in ("overall", *holo_env.SCENARIOS):
        for method in present_rows(records):
            rows = [r for r in records if r["method"] == method and scenario in ("overall", r["scenario"])]
            if not rows:
                continue
            success, effort, comfort = (over_models(rows, value) for value in
                                        (lambda r: 100 * r["success"], lambda r: r["effort"], lambda r: r["comfort"]))
            lines.append(f"| {scenario} | {method} | {success[2]} | {len(rows)} | {mean_std(*success, 1)} | "
                         f"{mean_std(*effort, 2)} | {mean_std(*comfort, 2)} |")
    return "\n".join(lines) + "\n"


def sweep_table(records: list[dict]) -> str:
    """Table II layout: overall success (%) per row (``labelled`` records) and terminal-cost
    setting, with the mean and best over the settings, each model on the episodes that it ran in
    every setting, then mean ± std over the models that ran the widest set of settings (a method without
    MPPI: on the episodes some planning method ran in every setting); empty unless some MPPI method
    ran more than one setting."""
    costs = sorted({cost_setting(r) for r in records} - {NO_COST}, key=lambda c: (SWEEP + (c,)).index(c))
    if len(costs) < 2:
        return ""
    lines = ["| method | models | episodes | " + " | ".join(costs) + " | mean | best |",
             "|---|---:|---:|" + "---:|" * (len(costs) + 2)]
    ran = {(r["method"], r.get("model", ""), r["scenario"], r["episode"], cost_setting(r)) for r in records}
    swept = {(s, e) for m, k, s, e, c in ran
             if c != NO_COST and all((m, k, s, e, other) in ran for other in costs)}
    for method in present_rows(records):
        rows = [r for r in records if r["method"] == method]
        if method not in PLANNING_ROWS:
            rows = [r for r in rows if (r["scenario"], r["episode"]) in swept] or rows
            success = mean_std(*over_models(rows, lambda r: 100 * r["success"]), 1)
            models = len({r.get("model", "") for r in rows})
            lines.append(f"| {method} | {models} | {len(rows)} | " + " | ".join("" for _ in costs) +
                         f" | {success} | {success} |")
            continue
        # the models that ran the widest set of settings (a model run at one setting only is no sweep)
        settings = {}
        for r in rows:
            settings.setdefault(r.get("model", ""), set()).add(cost_setting(r))
        widest = max(settings.values(), key=len)
        swept_models = [model for model, ran in settings.items() if ran == widest]
        per_model, episodes = [], 0
        for model in swept_models:
            mine = [r for r in rows if r.get("model", "") == model]
            # paired: only the episodes that every setting of this method ran with this model
            keys = {c: {(r["scenario"], r["episode"]) for r in mine if cost_setting(r) == c} for c in costs}
            common = set.intersection(*[k for k in keys.values() if k])
            episodes += len(common)
            per_model.append({c: 100 * np.mean([r["success"] for r in mine if cost_setting(r) == c and
                                                 (r["scenario"], r["episode"]) in common])
                              for c in costs if keys[c]})
        cells = [f"{np.mean([rates[c] for rates in per_model if c in rates]):.1f}"
                 if any(c in rates for rates in per_model) else "" for c in costs]
        means = [np.mean(list(rates.values())) for rates in per_model]
        bests = [max(rates.values()) for rates in per_model]
        lines.append(f"| {method} | {len(per_model)} | {episodes} | " + " | ".join(cells) +
                     f" | {mean_std(*spread(means), 1)} | {mean_std(*spread(bests), 1)} |")
    return "\n".join(lines) + "\n"


def timing_table(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """Table III as measured in the episodes: median +- std of one control step per row [ms], all
    models pooled."""
    lines = ["| method | steps | median ± std (ms) |", "|---|---:|---:|"]
    records = [r for r in at_cost(records, cost) if r.get("step_ms")]
    for method in present_rows(records):
        ms = np.concatenate([r["step_ms"] for r in records if r["method"] == method])
        lines.append(f"| {method} | {len(ms)} | {np.median(ms):.2f} ± {np.std(ms):.2f} |")
    return "\n".join(lines) + "\n"


def model_table(records: list[dict], validation: list[dict], collapsed: set[str], cost: str = DEFAULT_COST) -> str:
    """One row per learned model: its validation success, whether it is collapsed (FHP), and the
    overall success of every method it drove (methods with MPPI at ``cost``): the paired gain of
    planning, model by model."""
    records = at_cost(records, cost)
    rates = validation_success(validation)
    methods = [m for m in METHODS if m in MODEL_KIND and any(r["method"] == m for r in records)]
    lines = ["| model | validation success (%) | rows | " + " | ".join(methods) + " |",
             "|---|---:|---|" + "---:|" * len(methods)]
    for model in dict.fromkeys(r.get("model", "") for r in records if r["method"] in MODEL_KIND):
        cells = []
        for method in methods:
            rows = [r["success"] for r in records if r["method"] == method and r.get("model", "") == model]
            cells.append(f"{100 * np.mean(rows):.1f}" if rows else "")
        drove_prior = any(r["method"] in COLLAPSED_LABEL and r.get("model", "") == model for r in records)
        verdict = ("FHP, FHP+MPPI (collapsed)" if model in collapsed else "Prior, HOLO-MPPI" if model in rates
                   else "not validated" if drove_prior and rates else "")
        validated = f"{rates[model]:.1f}" if model in rates else ""
        lines.append(f"| `{model}` | {validated} | {verdict} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
