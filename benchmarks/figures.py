"""The paper's figures from the evaluation: ``python -m benchmarks.figures {success,trajectories,animation} --help``.

- ``success``: success rate per scenario and method, bars, from a ``benchmarks.evaluate`` run.
- ``trajectories``: one Intersection episode from the same initial state, every method's path
  over the road (the paper's trajectory figure), from the paths recorded by ``benchmarks.evaluate``.
- ``animation``: a GIF of one HOLO-MPPI episode per scenario with, at every step, the prior's
  plan (``U_prior`` rolled along the bicycle model), a sample of MPPI's roll-outs and the refined
  plan drawn over the scene.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import holo_env
from agents.cli import add_config_options, option
from agents.planning.setup import DEFAULT_SETUP, SETUPS
from benchmarks.episodes import load_models
from benchmarks.records import DEFAULT_COST, at_cost, distinct_models, read_log, run_id
from benchmarks.tables import collapsed_priors, labelled, over_models, present_rows, row_base, row_order

METHOD_COLOURS = {"MPPI": "tab:blue", "SAC": "tab:orange", "Prior": "tab:purple", "FHP": "tab:pink",
                  "SAC+MPPI": "tab:brown", "FHP+MPPI": "tab:olive", "HOLO-MPPI": "tab:red", "Expert": "tab:green"}
SPARE_COLOURS = ("tab:cyan", "tab:gray", "black", "gold", "navy", "lime")  # more rows of one method (families)


def row_colours(rows: list[str]) -> dict[str, str]:
    """A distinct colour per table row: its method's, then spare ones for further rows of that method."""
    colours: dict[str, str] = {}
    spare = iter(SPARE_COLOURS * 4)
    for row in rows:
        colour = METHOD_COLOURS.get(row_base(row))
        colours[row] = colour if colour is not None and colour not in colours.values() else next(spare)
    return colours


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_records(run: Path) -> list[dict]:
    """The episodes of a ``benchmarks.evaluate`` run, ``labelled`` by its FHP rule (the collapse
    ratio of its last validating invocation)."""
    log = run / "episodes.jsonl"
    if not log.exists():
        raise SystemExit(f"no {log}: run python -m benchmarks.evaluate --out {run} first")
    sessions = run / "sessions.jsonl"
    ratios = [s["collapse_ratio"] for s in map(json.loads, sessions.read_text().splitlines() if sessions.exists() else [])
              if "collapse_ratio" in s]
    return labelled(distinct_models(read_log(log), log),
                    collapsed_priors(distinct_models(read_log(run / "validation.jsonl")), *ratios[-1:]))


def plot_success(records: list[dict], path: Path, cost: str) -> None:
    """Bars of success (%) per scenario (and overall) for every row of ``benchmarks.tables.labelled``
    records, MPPI methods at ``cost``; with several models, the mean over them and +- std as error bars."""
    plt = _pyplot()
    records = at_cost(records, cost)
    methods = present_rows(records)
    groups = [*holo_env.SCENARIOS, "overall"]
    width = 0.8 / max(1, len(methods))
    colours = row_colours(methods)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for k, method in enumerate(methods):
        rates, errors = [], []
        for group in groups:
            rows = [r for r in records if r["method"] == method and group in ("overall", r["scenario"])]
            mean, std, _ = over_models(rows, lambda r: 100 * r["success"]) if rows else (np.nan, 0.0, 0)
            rates.append(mean)
            errors.append(std)
        models = len({run_id(r) for r in records if r["method"] == method})
        episodes = sum(r["method"] == method for r in records)
        label = f"{method} ({episodes} ep." + (f", {models} models)" if models > 1 else ")")
        ax.bar(np.arange(len(groups)) + (k - (len(methods) - 1) / 2) * width, rates, width, label=label,
               color=colours[method], yerr=errors if models > 1 else None, capsize=2)
    ax.set_xticks(np.arange(len(groups)), [g.capitalize() for g in groups])
    several = any(len({run_id(r) for r in records if r["method"] == m}) > 1 for m in methods)
    ax.set_ylabel("success (%)" + ("\nbars: ± std over models" if several else ""))
    ax.set_ylim(0, 100)
    # rows named by their prior's family get long: two columns, and the saved area grows to hold them
    ax.legend(fontsize=8, ncols=min(2, len(methods)), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def road_image(graph, center: np.ndarray, size_m: float, scale: float = 0.25) -> tuple[np.ndarray, list[float]]:
    """``(rgb (n, n, 3), extent)`` of the road around ``center`` for ``imshow(extent=...)``, world metres."""
    from holo_env.bev import BirdsEyeView, ego_pixel
    from holo_env.render import PALETTE

    n = int(size_m / scale)
    view = BirdsEyeView(graph, n, scale)
    pixel = ego_pixel(center, scale)
    grey = view.static_view(pixel)
    rgb = np.zeros(grey.shape + (3,), np.uint8)
    for level, colour in PALETTE.items():
        rgb[grey == level] = colour
    x0 = (pixel[0] - n // 2) * scale
    y0 = (pixel[1] - n // 2) * scale
    return rgb, [x0, x0 + n * scale, y0 + n * scale, y0]


def first_model_each(records: list[dict]) -> list[dict]:
    """The records of each method's first run (``run_id``: model path and sampler seed): one per method for the figure."""
    first: dict[str, str] = {}
    for r in records:
        first[r["method"]] = min(first.get(r["method"], run_id(r)), run_id(r))
    return [r for r in records if run_id(r) == first[r["method"]]]


def telling_episode(records: list[dict], scenario: str = "intersection") -> int:
    """The first episode every method ran where HOLO-MPPI succeeded and most others did not
    (the paper's figure shows such a case); the first common episode if there is none."""
    by_episode: dict[int, dict[str, bool]] = {}
    for r in first_model_each(at_cost(records, DEFAULT_COST)):
        if r["scenario"] == scenario and r.get("path"):
            by_episode.setdefault(r["episode"], {})[r["method"]] = r["success"]
    methods = {m for runs in by_episode.values() for m in runs}
    common = sorted(e for e, runs in by_episode.items() if set(runs) == methods)
    if not common:
        raise SystemExit(f"no {scenario} episode with recorded paths for every method")
    scored = [(any(ok for m, ok in runs.items() if row_base(m) == "HOLO-MPPI"), -sum(runs.values()), -e)
              for e, runs in ((e, by_episode[e]) for e in common)]
    best = max(range(len(common)), key=lambda i: scored[i])
    return common[best] if scored[best][0] else common[0]


def plot_trajectories(records: list[dict], episode: int, path: Path, scenario: str = "intersection") -> None:
    import gymnasium as gym

    plt = _pyplot()
    rows = [r for r in first_model_each(at_cost(records, DEFAULT_COST))
            if r["scenario"] == scenario and r["episode"] == episode and r.get("path")]
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=rows[0]["seed"])
    u = env.unwrapped
    points = np.vstack([np.asarray(r["path"]) for r in rows] + [u.goal[None]])
    center = 0.5 * (points.min(0) + points.max(0))
    size = float(np.max(points.max(0) - points.min(0))) + 30.0
    rgb, extent = road_image(u.lane_graph, center, size)
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.imshow(rgb, extent=extent)
    colours = row_colours(sorted({r["method"] for r in rows}, key=row_order))
    for r in sorted(rows, key=lambda r: row_order(r["method"])):
        xy = np.asarray(r["path"])
        outcome = "goal" if r["success"] else "crash" if r["crashed"] else "off-road" if r["offroad"] else "time-out"
        ax.plot(xy[:, 0], xy[:, 1], "-", lw=2, color=colours[r["method"]], label=f"{r['method']}: {outcome}")
        ax.plot(*xy[-1], "o", ms=5, color=colours[r["method"]])
    ax.plot(*points[0], "s", color="white", ms=7, mec="black", label="start")
    ax.plot(*u.goal, "*", color="gold", ms=14, mec="black", label="goal")
    ax.set_title(f"{scenario.capitalize()}, seed {rows[0]['seed']} ({rows[0]['manoeuvre']}): one initial state",
                 fontsize=10)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    env.close()


def _to_pixels(points: np.ndarray, env) -> np.ndarray:
    """World ``(..., 2)`` -> pixel ``(col, row)`` of ``holo_env.render.render_frame`` (centred on the ego)."""
    from holo_env.bev import ego_pixel
    from holo_env.render import RENDER_SCALE, RENDER_SIZE

    center = ego_pixel(env.ego.position, RENDER_SCALE)
    return points / RENDER_SCALE - 0.5 - center + RENDER_SIZE // 2


def annotated_frame(env, planner, samples: int = 30, rng: np.random.Generator | None = None, window_m: float = 60.0):
    """The scene, ``window_m`` wide around the ego, with the prior's plan (purple), ``samples`` MPPI
    roll-outs (light grey) and the refined plan (red)."""
    import torch
    from PIL import Image, ImageDraw

    from holo_env.render import RENDER_SCALE, RENDER_SIZE, render_frame

    u = env.unwrapped
    image = Image.fromarray(render_frame(u))
    draw = ImageDraw.Draw(image)
    refiner = planner.refiner
    result, prior = refiner.last_result, refiner.last_prior
    rng = rng or np.random.default_rng(0)

    def path(controls) -> list[tuple]:  # the ego's positions under ``controls`` (H, 2), by the planner's model
        states = refiner.solver.rollout(torch.as_tensor(u.ego_state(), dtype=torch.float32),
                                        torch.as_tensor(np.asarray(controls), dtype=torch.float32)[None])
        return [tuple(p) for p in _to_pixels(states[0, :, :2].numpy(), u)]

    if result is not None:
        states = result.states.cpu().numpy()
        for k in rng.choice(len(states), size=min(samples, len(states)), replace=False):
            draw.line([tuple(p) for p in _to_pixels(states[k, :, :2], u)], fill=(215, 215, 215), width=1)
    if prior is not None:
        draw.line(path(prior), fill=(170, 60, 200), width=3)
    if result is not None:
        draw.line(path(result.plan.cpu().numpy()), fill=(230, 40, 40), width=3)
    half = min(RENDER_SIZE, int(window_m / RENDER_SCALE)) // 2
    return image.crop((RENDER_SIZE // 2 - half, RENDER_SIZE // 2 - half, RENDER_SIZE // 2 + half, RENDER_SIZE // 2 + half))


def record_animation(scenario: str, seed: int, models: dict, path: Path, size: int = 320, max_steps: int = 150,
                     setup: str = "ours") -> dict:
    """One HOLO-MPPI episode with the planner setup ``setup`` as a GIF (``size`` px, 5 frames per second: real time)."""
    import gymnasium as gym

    from agents.holo_mppi import HoloMPPI

    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    obs, _ = env.reset(seed=seed)
    planner = HoloMPPI(models["prior"], env, world_model=models.get("world_model"), setup=setup)
    frames, done, info = [], False, {}
    while not done and len(frames) < max_steps:
        action, _ = planner.predict(obs)
        frames.append(annotated_frame(env, planner).resize((size, size)))
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 * env.unwrapped.config.dt),
                   loop=0, optimize=True)
    return {"scenario": scenario, "seed": seed, "frames": len(frames), "success": bool(info.get("is_success"))}


@dataclass(frozen=True)
class SuccessFigure:
    """success bars of a benchmarks.evaluate run"""

    run: Path = Path("runs/evaluate")  # the --out folder of the run
    cost: str = DEFAULT_COST  # terminal-cost setting of the MPPI methods
    out: Path | None = None  # default: <run>/success.png


@dataclass(frozen=True)
class TrajectoriesFigure:
    """every method's path in one Intersection episode"""

    run: Path = Path("runs/evaluate")  # the --out folder of the run
    episode: int | None = None  # default: a telling one (telling_episode)
    out: Path = Path("docs/images/trajectories.png")  # the figure


@dataclass(frozen=True)
class AnimationFigure:
    """GIFs of HOLO-MPPI, one per scenario"""

    prior: str = "models/prior_dagger.zip"  # the high-level prior
    setup: str = option(DEFAULT_SETUP, choices=sorted(SETUPS))  # the planner setup
    world_model: str = "models/world_model.pt"  # the world model's image residual
    seed: int = 7  # the first episode seed to try
    tries: int = 1  # keep the first of this many seeds from --seed whose episode reaches the goal
    scenarios: tuple[str, ...] = option(tuple(holo_env.SCENARIOS), choices=holo_env.SCENARIOS, nargs="+")  # one GIF each
    out_dir: Path = Path("docs/images")  # the GIFs' folder


FIGURES = {"success": SuccessFigure, "trajectories": TrajectoriesFigure, "animation": AnimationFigure}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="figure", required=True)
    for name, options in FIGURES.items():
        add_config_options(sub.add_parser(name, help=options.__doc__, description=options.__doc__), options)
    args = parser.parse_args(argv)
    if args.figure == "success":
        plot_success(read_records(args.run), args.out or args.run / "success.png", args.cost)
    elif args.figure == "trajectories":
        records = read_records(args.run)
        episode = telling_episode(records) if args.episode is None else args.episode
        plot_trajectories(records, episode, args.out)
        print(f"intersection episode {episode} -> {args.out}")
    else:
        from types import SimpleNamespace

        import torch

        torch.set_num_threads(1)
        models = load_models(SimpleNamespace(prior=args.prior, sac="", world_model=args.world_model))
        for scenario in args.scenarios:
            out = args.out_dir / f"holo_mppi_{scenario}.gif"
            for seed in range(args.seed, args.seed + max(1, args.tries)):
                info = record_animation(scenario, seed, models, out, setup=args.setup)
                if info["success"]:
                    break
            print(json.dumps({**info, "gif": str(out), "seeds_tried": seed - args.seed + 1}))


if __name__ == "__main__":
    main()
