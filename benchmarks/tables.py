"""The tables of a ``benchmarks.evaluate`` run, from its episode records (markdown).

Pure: records in (the fields of ``benchmarks.records``), tables out; nothing here runs an episode
or imports ``benchmarks.evaluate``. Rows: every method of ``benchmarks.evaluate``, with the
episodes of a collapsed prior (the FHP rule, ``collapsed_priors``) under the paper's ``FHP`` /
``FHP+MPPI`` (``labelled``). The spreads are the paper's: success +- the sample std over models
(the mean over a row's models of each model's rate), effort and comfort +- the sample std over
episodes (``summarise``, ``TABLE_I_NOTE``); Table II +- over models (``sweep_table``).
"""

from __future__ import annotations

import numpy as np

import holo_env
from benchmarks.records import (DEFAULT_COST, METHODS, MODEL_KIND, NO_COST, PLANNING_METHODS, SWEEP, at_cost,
                                cost_setting, record_family, run_id)

COLLAPSED_LABEL = {"Prior": "FHP", "HOLO-MPPI": "FHP+MPPI"}  # the rows of the methods driven by a collapsed prior
ROWS = ("Expert", "MPPI", "SAC", "Prior", "FHP", "SAC+MPPI", "FHP+MPPI", "HOLO-MPPI")  # the tables' row order
PLANNING_ROWS = (*PLANNING_METHODS, "FHP+MPPI")  # the rows with a terminal-cost setting
SETUP_ORDER = ("", "paper", "ours")  # rows of one method: by planner setup (agents.planning.setup) ...
# ... then by how its prior was trained (agents.model_files.model_family)
FAMILY_ORDER = ("BC", "DQN", "DAgger", "DAgger+DAgger", "DAgger pooled", "DAgger pooled+DAgger", "DAgger pooled+DAgger+DAgger",
                "DAgger+DQN")


def row_base(row: str) -> str:
    """The method of a table row: ``"HOLO-MPPI (DAgger prior), ours"`` -> ``"HOLO-MPPI"``."""
    return row.split(", ")[0].split(" (")[0].split(" [")[0]


def row_setup(row: str) -> str:
    """The planner setup of a table row: ``"MPPI, paper"`` -> ``"paper"`` (``""``: none named)."""
    return row.partition(", ")[2].split(" [")[0]


def row_order(row: str) -> tuple:
    """Sort key of table rows: ``ROWS``, then the planner setup (``paper``, ``ours``, then others by
    name), then the prior's family (``FAMILY_ORDER``, unknown ones last)."""
    method = row.partition(", ")[0].split(" [")[0]
    family = method[len(row_base(row)):].strip(" ()").removesuffix(" prior")
    setup = row_setup(row)
    return (ROWS.index(row_base(row)), SETUP_ORDER.index(setup) if setup in SETUP_ORDER else len(SETUP_ORDER), setup,
            FAMILY_ORDER.index(family) if family in FAMILY_ORDER else len(FAMILY_ORDER), family)


def over_models(rows: list[dict], value) -> tuple[float, float, int]:
    """``(mean, std, models)`` of ``value(record)``: the mean per model, then the mean and the
    sample std (0 for one model) of those over the models. A model is a run (``run_id``): the same
    model, or vanilla MPPI, with another sampler seed counts as one more."""
    by_model: dict[str, list[float]] = {}
    for r in rows:
        by_model.setdefault(run_id(r), []).append(float(value(r)))
    return spread([np.mean(v) for v in by_model.values()])


def over_episodes(rows: list[dict], value) -> tuple[float, float, int]:
    """``(mean, std, episodes)`` of ``value(record)`` pooled over the episodes of all models: the
    mean and the sample std (0 for one episode) over the records, each episode weighing the same
    (so a model weighs by its number of episodes; with the same episodes per model, as in a
    paired run, the mean is that of the per-model means, and the std also holds the spread
    between models)."""
    return spread([float(value(r)) for r in rows])


def spread(values: list[float]) -> tuple[float, float, int]:
    """``(mean, sample std, count)`` of values (std 0 for one)."""
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0, len(values)


def mean_std(mean: float, std: float, count: int, digits: int) -> str:
    """``mean ± std``; the mean alone when ``count`` (the models or episodes the std is over) is one."""
    return f"{mean:.{digits}f}" if count == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def validation_success(validation: list[dict]) -> dict[str, float]:
    """Success (%) of each prior on its validation episodes."""
    return {m: 100 * np.mean([r["success"] for r in validation if r["model"] == m])
            for m in dict.fromkeys(r["model"] for r in validation)}


def collapsed_priors(validation: list[dict], ratio: float = 0.5) -> set[str]:
    """The FHP rule: the priors whose validation success is below ``ratio`` times the best prior's
    of the same family (``record_family``: BC priors against BC priors, DAgger against DAgger);
    none in a family of fewer than two priors."""
    rates = validation_success(validation)
    family = {r["model"]: record_family(r) for r in validation}
    collapsed = set()
    for name in set(family.values()):
        mine = {m: rate for m, rate in rates.items() if family[m] == name}
        if len(mine) >= 2:
            best = max(mine.values())
            collapsed |= {m for m, rate in mine.items() if rate < ratio * best}
    return collapsed


def row_name(record: dict, collapsed: set[str] = frozenset()) -> str:
    """The table row of a record: its method, ``FHP`` / ``FHP+MPPI`` for the ``Prior`` / ``HOLO-MPPI``
    episodes of a collapsed prior, and for those two the family of the prior that drove it, e.g.
    ``"Prior (DAgger)"``, ``"HOLO-MPPI (BC prior)"`` (none when the family is unknown)."""
    method = record["method"]
    setup = f", {record['setup']}" if record.get("setup") else ""
    if method not in COLLAPSED_LABEL:
        return method + setup
    base = COLLAPSED_LABEL[method] if record.get("model", "") in collapsed else method
    family = record_family(record)
    if not family:
        return base + setup
    return (f"{base} ({family})" if method == "Prior" else f"{base} ({family} prior)") + setup


def labelled(records: list[dict], collapsed: set[str] = frozenset()) -> list[dict]:
    """The records with ``method`` set to their table row (``row_name``: the method, the family of its
    prior, the planner setup). Records of one row name under different settings (their ``settings``
    digests: another env option, two setups given one ``--name``, a log from before the named
    setups beside newer records) are never pooled: each digest gets a row of its own, the digest in
    brackets after the name. A relabelled record keeps its cost setting explicitly (``cost_setting``
    infers it from the method for old records)."""
    rows = [{**r, "method": row_name(r, collapsed), "cost": cost_setting(r)}
            if r["method"] in COLLAPSED_LABEL or r.get("setup") else r for r in records]
    digests: dict[str, set[str]] = {}
    for r in rows:
        digests.setdefault(r["method"], set()).add(r.get("settings", ""))
    return [{**r, "method": f"{r['method']} [{r.get('settings') or 'before named setups'}]"}
            if len(digests[r["method"]]) > 1 else r for r in rows]


def present_rows(records: list[dict]) -> list[str]:
    return sorted({r["method"] for r in records if row_base(r["method"]) in ROWS}, key=row_order)


TABLE_I_NOTE = ("Success: the mean over a row's models of each model's success rate, ± the sample std over "
                "the models (none with one model; a run with another MPPI sampler seed counts as a model). "
                "Effort and comfort: the mean ± the sample std over the "
                "row's episodes, pooled over all its models (each episode weighs the same, so a model weighs by "
                "its episodes: equally in a paired run, where every model ran the same ones). As the paper's "
                "Table I: its MPPI row, with no learned model, has an effort and comfort ± and no success ±.")


def summarise(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """Table I layout, then ``TABLE_I_NOTE``: per scenario (and overall) and row (``labelled``
    records), success % as mean ± std over the models (``over_models``; none with one model),
    effort and comfort as mean ± std over the episodes, all models pooled (``over_episodes``); the
    MPPI methods at terminal-cost setting ``cost``. Records: ``method``, ``scenario``, ``model``,
    ``cost``, ``success``, ``effort``, ``comfort``."""
    lines = ["| scenario | method | models | episodes | success (%) | ctrl effort | ctrl comfort |",
             "|---|---|---:|---:|---:|---:|---:|"]
    records = at_cost(records, cost)
    for scenario in ("overall", *holo_env.SCENARIOS):
        for method in present_rows(records):
            rows = [r for r in records if r["method"] == method and scenario in ("overall", r["scenario"])]
            if not rows:
                continue
            success = over_models(rows, lambda r: 100 * r["success"])
            effort, comfort = (over_episodes(rows, lambda r, k=k: r[k]) for k in ("effort", "comfort"))
            lines.append(f"| {scenario} | {method} | {success[2]} | {len(rows)} | {mean_std(*success, 1)} | "
                         f"{mean_std(*effort, 2)} | {mean_std(*comfort, 2)} |")
    return "\n".join(lines) + "\n\n" + TABLE_I_NOTE + "\n"


BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 2000, 0


def best_bias(success: np.ndarray, strata: np.ndarray | None = None, resamples: int = BOOTSTRAP_RESAMPLES,
              seed: int = BOOTSTRAP_SEED) -> float:
    """The expected upward bias, in points, of "best": the largest of ``k`` success rates, each
    estimated on the same ``n`` episodes, as an estimate of the best setting's true rate
    (``E[max_c rate_c] - max_c true_c``).

    ``success``: ``(n, k)`` 0/1, row ``i`` episode ``i`` under every setting (the settings ran the
    same seeds: their errors are correlated, so rows are resampled whole). ``strata``: ``(n,)``
    labels (the scenario) resampled within, as the design fixes the episodes per scenario; None:
    one stratum.

    Method: ``resamples`` bootstrap draws of the episodes give the rates' noise ``e*`` (``(B, k)``),
    added around the rates shrunk toward their mean by the share of their spread (sum of squared
    deviations) that the noise does not explain, ``max(0, 1 - E*[noise spread] / spread)`` (a
    method-of-moments empirical-Bayes estimate of the true spread): a plain bootstrap takes the
    noise in the spread for real and underestimates the bias (``TABLE_II_NOTE`` gives both in
    simulation; further: 0.0 for 0.0 with one setting 30 points above the others, about 1.3 points
    sd of one data set's estimate). Fixed ``seed``: the same records give the same table."""
    x = np.asarray(success, dtype=bool)
    n, k = x.shape
    if n == 0 or k < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    labels = np.zeros(n) if strata is None else np.asarray(strata)
    # (B, n) row indices, each stratum resampled within itself so it keeps its number of episodes
    draws = np.concatenate([rows[rng.integers(0, len(rows), (resamples, len(rows)))]
                            for rows in (np.flatnonzero(labels == s) for s in np.unique(labels))], axis=1)
    rates = x.mean(0)
    noise = x[draws].mean(1) - rates  # (B, k)
    noise -= noise.mean(0)  # its mean is 0 but for the finite number of draws (~0.1 points at 2000)
    observed = float(((rates - rates.mean()) ** 2).sum())
    expected_noise = float(((noise - noise.mean(1, keepdims=True)) ** 2).sum(1).mean())
    keep = max(0.0, 1.0 - expected_noise / observed) if observed > 0 else 0.0
    means = rates.mean() + keep * (rates - rates.mean())
    return 100 * float((means + noise).max(1).mean() - means.max())


TABLE_II_NOTE = ("Mean and best: over the settings, per model on the episodes it ran in every setting, then "
                 "the mean ± the sample std over the models (none with one model). Best's bias: how much "
                 "\"best\" is expected to overstate the best setting's true success, as the best of several "
                 "noisy rates (each with a standard error of 4.6 points at 70 % on 100 episodes); per model, then "
                 "the mean over the models; best minus it estimates the best setting's success. It is a "
                 f"bootstrap of the episodes ({BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}, within "
                 "each scenario, the same draw for every setting as they ran the same seeds) around the "
                 "settings' rates shrunk toward their mean by the share of their spread that the bootstrap's "
                 "noise does not explain: a plain bootstrap takes the noise in the spread for real and "
                 "underestimates the bias (in simulation, six equal settings on 100 episodes at 70 %: 2.3 "
                 "points on average where the truth is 5.7; this estimate 4.7-4.9, and 1-2 points high when "
                 "the settings truly differ by 5-10 points; benchmarks.tables.best_bias).")


def sweep_table(records: list[dict]) -> str:
    """Table II layout, then ``TABLE_II_NOTE``: overall success (%) per row (``labelled``
    records) and terminal-cost setting, with the mean and best over the settings and the expected
    upward bias of the best (``best_bias``, per model on its paired episodes, then the mean over
    the models), each model on the episodes that it ran in every setting, then mean ± std over
    the models that ran the widest set of settings (a method without MPPI: on the episodes some
    planning method ran in every setting); empty unless some MPPI method ran more than one
    setting. Records: ``method``, ``model``, ``scenario``, ``episode``, ``cost``, ``success``."""
    costs = sorted({cost_setting(r) for r in records} - {NO_COST}, key=lambda c: (SWEEP + (c,)).index(c))
    if len(costs) < 2:
        return ""
    lines = ["| method | models | episodes | " + " | ".join(costs) + " | mean | best | best's bias |",
             "|---|---:|---:|" + "---:|" * (len(costs) + 3)]
    ran = {(r["method"], run_id(r), r["scenario"], r["episode"], cost_setting(r)) for r in records}
    swept = {(s, e) for m, k, s, e, c in ran
             if c != NO_COST and all((m, k, s, e, other) in ran for other in costs)}
    for method in present_rows(records):
        rows = [r for r in records if r["method"] == method]
        if row_base(method) not in PLANNING_ROWS:
            rows = [r for r in rows if (r["scenario"], r["episode"]) in swept] or rows
            success = mean_std(*over_models(rows, lambda r: 100 * r["success"]), 1)
            models = len({run_id(r) for r in rows})
            lines.append(f"| {method} | {models} | {len(rows)} | " + " | ".join("" for _ in costs) +
                         f" | {success} | {success} |  |")
            continue
        # the models that ran the widest set of settings (a model run at one setting only is no sweep)
        settings = {}
        for r in rows:
            settings.setdefault(run_id(r), set()).add(cost_setting(r))
        widest = max(settings.values(), key=len)
        swept_models = [model for model, ran in settings.items() if ran == widest]
        per_model, biases, episodes = [], [], 0
        for model in swept_models:
            mine = [r for r in rows if run_id(r) == model]
            # paired: only the episodes that every setting of this method ran with this model
            keys = {c: {(r["scenario"], r["episode"]) for r in mine if cost_setting(r) == c} for c in costs}
            common = sorted(set.intersection(*[k for k in keys.values() if k]))
            ran_costs = [c for c in costs if keys[c]]
            episodes += len(common)
            outcome = {(r["scenario"], r["episode"], cost_setting(r)): bool(r["success"]) for r in mine}
            success = np.array([[outcome[s, e, c] for c in ran_costs] for s, e in common],
                               dtype=bool).reshape(len(common), len(ran_costs))  # (episodes, settings)
            per_model.append(dict(zip(ran_costs, 100 * success.mean(0))))
            biases.append(best_bias(success, np.array([s for s, _ in common])))
        cells = [f"{np.mean([rates[c] for rates in per_model if c in rates]):.1f}"
                 if any(c in rates for rates in per_model) else "" for c in costs]
        means = [np.mean(list(rates.values())) for rates in per_model]
        bests = [max(rates.values()) for rates in per_model]
        lines.append(f"| {method} | {len(per_model)} | {episodes} | " + " | ".join(cells) +
                     f" | {mean_std(*spread(means), 1)} | {mean_std(*spread(bests), 1)} | {np.mean(biases):.1f} |")
    return "\n".join(lines) + "\n\n" + TABLE_II_NOTE + "\n"


def outcome(record: dict) -> str:
    """How an episode ended: ``success``, ``crash``, ``off-road`` or ``time-out``."""
    return ("success" if record["success"] else "crash" if record.get("crashed") else
            "off-road" if record.get("offroad") else "time-out")


OUTCOMES = ("success", "crash", "off-road", "time-out")


def outcome_table(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """How the episodes ended, per row and scenario: counts of success / crash / off-road / time-out
    (all models pooled; MPPI methods at ``cost``)."""
    lines = ["| method | scenario | episodes | " + " | ".join(OUTCOMES) + " |", "|---|---|---:|" + "---:|" * len(OUTCOMES)]
    records = at_cost(records, cost)
    for method in present_rows(records):
        for scenario in ("overall", *holo_env.SCENARIOS):
            rows = [outcome(r) for r in records if r["method"] == method and scenario in ("overall", r["scenario"])]
            if rows:
                lines.append(f"| {method} | {scenario} | {len(rows)} | " + " | ".join(str(rows.count(o)) for o in OUTCOMES) + " |")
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
