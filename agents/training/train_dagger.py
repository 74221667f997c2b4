"""A meta-action prior by DAgger on the traffic-aware expert: ``python -m agents.training.train_dagger --help``.

DAgger (Ross et al., 2011) against the covariate shift of plain imitation: iteration ``i`` drives
``--episodes`` episodes (cycling through ``--scenarios``, by default each once) with the mixture
that executes the expert's meta-action with probability ``beta_i = beta_start * beta_decay ** i``
and the learner's otherwise (iteration 0 is the expert alone, i.e. behaviour cloning, unless
``--init`` gives a learner to start from); **every** visited state is labelled with the expert's
choice (``agents.training.expert.TrafficAwareExpert``, canonical labels) and added to the
aggregated data set; the learner (the paper's network, ``agents.networks.policy``, as an SB3 DQN
``q_net``) then takes about ``--updates`` gradient steps of cross-entropy (whole passes over all of
it), from its previous weights: a fixed number of steps per iteration, so that the first small data
sets are fitted as well as the last large one (a few passes over a small first data set leave the
network predicting its majority label, IDLE).

``--traffic-profiles default paper`` mixes the traffic profiles (``EnvConfig.traffic_profile``): each
cycle through ``--scenarios`` drives the next profile; ``--scenarios`` may name the held-out types
(``holo_env.UNSEEN_SCENARIOS``) too, for a fine-tuning round on them.

After each iteration the learner drives ``--eval-episodes`` held-out episodes per scenario (seeds
``10_000`` onwards, as the DQN and SAC runs' ``eval.csv``) of the four and any held-out type named, on
every profile of the mix: ``eval.csv`` (one row per iteration and scenario, ``name/paper`` on the paper
profile; ``timesteps`` is the number of labelled states) and ``learning_curves.png``.

``--teacher observed`` labels with ``ObservedStateExpert`` (the search on observed poses and speeds)
instead of the privileged ``TrafficAwareExpert``, ``--teacher mixed`` fits half of each label (the
privileged one executed); ``--also-label observed`` records that teacher's label of
every state too (``label_observed``, never fitted), and ``--history-frames k`` the state's motion
history (``holo_env.history.MotionHistory``, key ``motion``): one roll-out, several fits to compare
(``studies.prior_levers``). ``--workers N`` drives the roll-outs on N processes (forkserver); each
episode's mixture draws its own generator (``[seed, iteration, episode]``), so the data equal one
process's, episode for episode. The episodes of an unfinished iteration are saved every
``SAVE_EVERY`` (``data/iteration_<i>.partial/``) and a resumed run drives only the rest.

A ``--batch-size`` larger than the aggregated data set is all of it: each pass is then one
full-batch step (``--updates`` passes), so small first data sets and short test runs need no
batch size of their own.

Files in ``--out-dir``: ``data/iteration_<i>.npz`` (the states labelled in iteration i),
``iterations/model_<i>.zip`` (the learner after it), ``iterations/state_<i>.pt`` (what else the
fit goes on from: Adam's moments, the batch order's generator, and a copy of ``status.json``),
``final_model.zip`` (the latest learner: an SB3 DQN zip that ``DQN.load``, ``benchmarks.evaluate
--prior`` and ``train_prior --init`` read), ``status.json`` (iterations done, labelled states, wall
time, per-iteration history) and ``config.json`` (with the command). ``--resume`` continues after the
last finished iteration with the weights, optimiser and generator it ended with, so a resumed run
gives the weights an uninterrupted one does: a kill loses at most the iteration it interrupted (its
data is kept when its collection had finished). A run from before the state files resumes with a
fresh optimiser (warned); an unreadable ``status.json`` is taken from the newest state file (warned).
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import shlex
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import holo_env
from agents.networks.policy import NetworkConfig
from agents.training.resume import parse_run, resumable_parser
from agents.training.runs import NonFiniteTraining, run_errors_exit, zip_problem
from agents.training.state_files import (NPZ_ERRORS, claim_folder, first_line, remove_stale_temporaries, write_atomically,
                                         write_json_atomically)
from agents.training.expert import ObservedStateExpert, TrafficAwareExpert
from agents.training.dagger_data import (OBSERVATION_KEYS, load_extra_data, load_npz, read_npz, save_npz,
                                        fit_targets)
from agents.training.train_bc import fit_labels, new_prior
from holo_env.observation import KINEMATICS_FEATURES
from holo_env.validation import check_choice, check_int, check_real

NEW_STATUS = {"iterations_done": 0, "timesteps": 0, "wall_time_s": 0.0}  # status.json of a run not started
ROLLOUT_SCENARIOS = holo_env.SCENARIOS + holo_env.UNSEEN_SCENARIOS  # the data's scenario indices
EVAL_SEED = 10_000  # the held-out evaluation episodes of every training CLI (agents.training.sb3_trainer.evaluate)
TEACHERS = {"privileged": TrafficAwareExpert, "observed": ObservedStateExpert}
EPISODE_KEYS = ("success", "scenario", "traffic_profile")  # one value per roll-out; the other keys one per state


@dataclass
class DaggerConfig:
    """One DAgger run (``python -m agents.training.train_dagger --help``)."""

    out_dir: str = "runs/dagger"  # data, per-iteration models, eval.csv, final_model.zip, status.json
    seed: int = 0  # random seed of the episodes, the mixture, the network and the batch order
    iterations: int = 10  # DAgger iterations (iteration 0 drives the expert alone, unless --init)
    episodes: int = 48  # episodes per iteration, cycling through --scenarios
    beta_decay: float = 0.5  # beta_i = beta_start * beta_decay ** i: the probability of executing the expert's action
    beta_start: float = 1.0  # beta of iteration 0 (with --init below 1: the given prior drives from the start)
    init: str = ""  # start the learner from this meta-action prior (a DAgger or BC zip; its network is the run's)
    scenarios: tuple[str, ...] = holo_env.SCENARIOS  # roll-outs cycle through these (one named twice: 2x the episodes)
    traffic_profiles: tuple[str, ...] = ("default",)  # each cycle through --scenarios drives the next of these
    updates: int = 1000  # gradient steps after each iteration, as whole passes over the aggregated data (at least one)
    batch_size: int = 256  # labelled states per gradient step (more than the data set holds: all of it)
    learning_rate: float = 3e-4  # Adam's step size
    eval_episodes: int = 10  # held-out episodes per scenario after each iteration (eval.csv)
    extra_data: tuple[str, ...] = ()  # other runs' labelled states to fit too: RUN_DIR (all its iterations) or RUN_DIR:A-B
    # TEACHERS: privileged reads the other drivers' routes and IDM accelerations from the simulator, observed
    # sees their poses and speeds only; mixed fits half of each (studies/results/prior_levers.md)
    teacher: str = "privileged"  # whose labels are fitted: privileged, observed or mixed (the privileged one drives)
    also_label: tuple[str, ...] = ()  # teachers whose labels are recorded beside it (label_<name>), not fitted
    history_frames: int = 1  # >1: also record holo_env.history.MotionHistory's past blocks (data key "motion")
    workers: int = 1  # processes driving the roll-outs (the data equal one process's, episode for episode)
    # the prior's network: the paper's sizes, the goal scaled by 20 (docs/training.md#the-policy-network:
    # 63.2 +- 1.7% on the benchmark against 59.3 +- 8.5% unscaled, four seeds each)
    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(goal_input_scale=20.0))

    def __post_init__(self):
        """Every number checked (finite, in range) before a run starts: ``ValueError`` naming the field."""
        for name in ("iterations", "episodes", "updates", "batch_size"):
            check_int("DaggerConfig", name, getattr(self, name), 1, 10**9)
        check_int("DaggerConfig", "iterations", self.iterations, 1, 999)  # training_seed: 1000 seeds per iteration
        check_int("DaggerConfig", "episodes", self.episodes, 1, 1000)
        check_int("DaggerConfig", "seed", self.seed, 0, 4000)  # training_seed below 2**32
        check_int("DaggerConfig", "eval_episodes", self.eval_episodes, 0, 1000)  # 0: no evaluation
        check_int("DaggerConfig", "history_frames", self.history_frames, 1, 100)
        check_int("DaggerConfig", "workers", self.workers, 1, 256)
        check_choice("DaggerConfig", "teacher", self.teacher, (*TEACHERS, "mixed"))
        for name in self.also_label:
            check_choice("DaggerConfig", "also_label", name, tuple(TEACHERS))
        for name in ("beta_decay", "beta_start"):
            check_real("DaggerConfig", name, getattr(self, name), 0.0, 1.0)
        check_real("DaggerConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)
        from agents.training.runs import check_network

        check_network("DaggerConfig", self.network)
        known = holo_env.SCENARIOS + holo_env.UNSEEN_SCENARIOS
        unknown = [name for name in self.scenarios if name not in known]
        if unknown or not self.scenarios:
            raise ValueError(f"DaggerConfig.scenarios must name some of {', '.join(known)}, "
                             f"got {' '.join(self.scenarios) or 'none'}")
        unknown = [name for name in self.traffic_profiles if name not in holo_env.TRAFFIC_PROFILES]
        if unknown or not self.traffic_profiles:
            raise ValueError(f"DaggerConfig.traffic_profiles must name some of {', '.join(holo_env.TRAFFIC_PROFILES)}, "
                             f"got {' '.join(self.traffic_profiles) or 'none'}")

    @property
    def driver(self) -> str:
        """The teacher whose label is executed and saved as ``label`` (mixed: the privileged one)."""
        return "privileged" if self.teacher == "mixed" else self.teacher

    @property
    def labellers(self) -> tuple[str, ...]:
        """Every teacher that labels the states: the driver first."""
        mixed = ("observed",) if self.teacher == "mixed" else ()
        return tuple(dict.fromkeys((self.driver, *mixed, *self.also_label)))

    def episode_env(self, episode: int) -> tuple[str, str]:
        """``(scenario, traffic profile)`` of a roll-out episode: the scenarios cycle, and each cycle
        the next profile."""
        cycle, position = divmod(episode, len(self.scenarios))
        return self.scenarios[position], self.traffic_profiles[cycle % len(self.traffic_profiles)]

    def evaluated(self) -> list[tuple[str, str]]:
        """The held-out ``(scenario, profile)`` pairs after each iteration: the four and any held-out
        type of --scenarios, on each profile of the mix."""
        names = dict.fromkeys(holo_env.SCENARIOS + tuple(self.scenarios))
        return [(name, profile) for profile in dict.fromkeys(self.traffic_profiles) for name in names]


def eval_key(scenario: str, profile: str) -> str:
    """``eval.csv``'s scenario column: the name on the default profile, ``name/profile`` otherwise."""
    return scenario if profile == "default" else f"{scenario}/{profile}"


def training_seed(config: DaggerConfig, iteration: int, episode: int) -> int:
    """Seeds of the training episodes: apart from the evaluation (10_000+), validation (100_000+)
    and benchmark (200_000+) seeds of ``benchmarks.evaluate``."""
    return 1_000_000 * (config.seed + 1) + 1_000 * iteration + episode


def beta(config: DaggerConfig, iteration: int) -> float:
    """The probability that the mixture of ``iteration`` executes the expert's meta-action."""
    return config.beta_start * config.beta_decay ** iteration


def collect(config: DaggerConfig, iteration: int, learner: str | None, run: "DaggerRun | None" = None,
            resume: bool = False) -> dict[str, np.ndarray]:
    """One iteration's roll-outs with the beta-mixture (``learner``, a model path, None: the expert
    alone), episode ``e`` in ``config.episode_env(e)`` (scenario, traffic profile), on
    ``config.workers`` processes; every state labelled by the teacher (and ``also_label``'s).

    With ``run``, the episodes done so far are saved every ``SAVE_EVERY`` (``DaggerRun.partial_path``)
    and with ``resume`` the collection starts after those saved: each episode depends on its seed alone.

    :return: ``kinematics (N, 10, 7)``, ``image (N, 1, 80, 80)``, ``goal (N, 2)``, ``label (N,)``,
        ``expert_executed (N,)``, ``label_<teacher> (N,)`` of ``also_label``, ``motion (N, 10, 7 (k - 1))``
        with ``history_frames`` k > 1, and the roll-outs' ``success (E,)``, ``scenario (E,)`` (indices
        into ``ROLLOUT_SCENARIOS``) and ``traffic_profile (E,)`` (into ``holo_env.TRAFFIC_PROFILES``).
    """
    done = run.partial(iteration) if run and resume else []
    todo = range(len(done), config.episodes)
    desc = f"iteration {iteration} roll-outs (beta {beta(config, iteration):.3f})"
    with tqdm(total=config.episodes, initial=len(done), desc=desc, file=sys.stderr, leave=False) as bar:
        for episode in episode_results(config, iteration, learner, todo):
            done.append(episode)
            bar.update()
            if run and len(done) % SAVE_EVERY == 0 and len(done) < config.episodes:
                run.save_partial(iteration, done)
    return {**merge_episodes(done), "teacher": np.asarray(config.driver)}


SAVE_EVERY = 16  # roll-outs between saves of an iteration's partial data (a kill loses at most these)


def episode_results(config: DaggerConfig, iteration: int, learner: str | None, episodes):
    """Each of ``episodes``' data (``EpisodeCollector.episode``) in order, from ``config.workers`` processes."""
    if config.workers == 1 or len(episodes) < 2:
        collector = EpisodeCollector(config, iteration, learner)
        try:
            yield from map(collector.episode, episodes)
        finally:
            collector.close()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(config.workers, len(episodes)), mp_context=mp.get_context("forkserver"),
                             initializer=_start_worker, initargs=(config, iteration, learner)) as pool:
        yield from pool.map(_worker_episode, episodes)


_WORKER: "EpisodeCollector | None" = None


def _start_worker(config: DaggerConfig, iteration: int, learner: str | None) -> None:
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = EpisodeCollector(config, iteration, learner)


def _worker_episode(episode: int) -> dict[str, np.ndarray]:
    return _WORKER.episode(episode)


class EpisodeCollector:
    """Drives single roll-out episodes of one iteration: the envs and teachers of each (scenario,
    profile), made when first needed, and the learner read from its file."""

    def __init__(self, config: DaggerConfig, iteration: int, learner: str | None):
        self.config, self.iteration = config, iteration
        self.learner = None
        if learner is not None:
            from agents.model_files import load_sb3_model

            self.learner = load_sb3_model("prior", learner, option="--init")
        self.envs: dict = {}

    def _env(self, name: str, profile: str):
        if (name, profile) not in self.envs:
            from holo_env.history import MotionHistory

            env = MotionHistory(gym.make(holo_env.scenario_env_id(name), action_type="high", traffic_profile=profile),
                                frames=self.config.history_frames)
            teachers = {t: TEACHERS[t](env.unwrapped) for t in self.config.labellers}
            self.envs[name, profile] = env, teachers
        return self.envs[name, profile]

    def episode(self, episode: int) -> dict[str, np.ndarray]:
        """The states of roll-out ``episode`` and their labels (``collect``'s keys, E = 1)."""
        config = self.config
        name, profile = config.episode_env(episode)
        env, teachers = self._env(name, profile)
        rng = np.random.default_rng([config.seed, self.iteration, episode])  # the mixture's draws
        mixture = beta(config, self.iteration)
        others = config.labellers[1:]
        rows = {key: [] for key in (*OBSERVATION_KEYS, "label", "expert_executed", *(f"label_{t}" for t in others))}
        width = len(KINEMATICS_FEATURES)
        obs, _ = env.reset(seed=training_seed(config, self.iteration, episode))
        done = False
        while not done:
            label = teachers[config.driver]()
            use_expert = self.learner is None or rng.uniform() < mixture
            action = label if use_expert else int(self.learner.predict(learner_view(self.learner, obs),
                                                                     deterministic=True)[0])
            for key in OBSERVATION_KEYS:
                rows[key].append(obs[key][:, :width] if key == "kinematics" else obs[key])
            for t in others:
                rows[f"label_{t}"].append(teachers[t]())
            rows["label"].append(label)
            rows["expert_executed"].append(use_expert)
            if config.history_frames > 1:
                rows.setdefault("motion", []).append(obs["kinematics"][:, width:])
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        return {**{k: np.asarray(v) for k, v in rows.items()}, "success": np.asarray([bool(info["is_success"])]),
                "scenario": np.asarray([ROLLOUT_SCENARIOS.index(name)]),
                "traffic_profile": np.asarray([holo_env.TRAFFIC_PROFILES.index(profile)])}

    def close(self) -> None:
        for env, _ in self.envs.values():
            env.close()


def learner_view(model, obs: dict) -> dict:
    """``obs`` as ``model`` reads it: a single-frame prior sees the first block of a ``MotionHistory``
    observation (the env's own kinematics), a history prior all of it."""
    width = model.observation_space["kinematics"].shape[-1]
    return {**obs, "kinematics": obs["kinematics"][..., :width]}


def merge_episodes(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One data set of episodes' arrays, in their order (every key concatenated)."""
    return {key: np.concatenate([e[key] for e in episodes]) for key in episodes[0]}


def split_episodes(data: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    """``merge_episodes`` undone, by the states per episode that ``data["episode_lengths"]`` holds."""
    ends = np.cumsum(data["episode_lengths"])
    starts = ends - data["episode_lengths"]
    return [{**{k: v[a:b] for k, v in data.items() if k not in EPISODE_KEYS + ("episode_lengths",)},
             **{k: data[k][e:e + 1] for k in EPISODE_KEYS}} for e, (a, b) in enumerate(zip(starts, ends))]


def evaluate_learner(model, episodes: int, pairs=None) -> dict[str, float]:
    """Success rate of the greedy learner on the held-out episodes of each ``(scenario, profile)``
    pair (default: the four on the default profile), keyed by ``eval_key``."""
    from agents.training.evaluate import run_episodes

    pairs = pairs or [(name, "default") for name in holo_env.SCENARIOS]

    policy = lambda obs, rng: int(model.predict(obs, deterministic=True)[0])  # noqa: E731
    return {eval_key(name, profile): run_episodes(policy, name, episodes, EVAL_SEED,
                                                  env_kwargs={"traffic_profile": profile})["success"]
            for name, profile in pairs}


def finished_data(run: "DaggerRun", iteration: int) -> dict[str, np.ndarray]:
    """The labelled states of a finished iteration, which a resumed run fits again; a missing or
    cut file is a ``SystemExit`` naming it (the models after it were fitted on it: no resume without it)."""
    path = run.data_path(iteration)
    try:
        return read_npz(path)
    except NPZ_ERRORS as error:
        raise SystemExit(f"error: cannot resume: {path}, the labelled states of finished iteration {iteration}, "
                         f"is not a whole data file ({first_line(error)}): restore it, or start afresh "
                         "with --overwrite") from None


class DaggerRun:
    """The files of one run (see the module docstring) and where it stands."""

    def __init__(self, config: DaggerConfig):
        self.config = config
        self.out = Path(config.out_dir)
        (self.out / "data").mkdir(parents=True, exist_ok=True)
        (self.out / "iterations").mkdir(parents=True, exist_ok=True)

    def data_path(self, i: int) -> Path:
        return self.out / "data" / f"iteration_{i}.npz"

    def partial_path(self, i: int) -> Path:
        """The folder of iteration ``i``'s roll-outs while it collects: ``chunk_<k>.npz`` the k-th
        ``SAVE_EVERY`` episodes (each written once: saving costs no more as the iteration grows)."""
        return self.out / "data" / f"iteration_{i}.partial"

    def save_partial(self, i: int, episodes: list[dict[str, np.ndarray]]) -> None:
        """The last ``SAVE_EVERY`` of ``episodes``, iteration ``i``'s done so far (``partial`` reads them back)."""
        chunk = episodes[-SAVE_EVERY:]
        self.partial_path(i).mkdir(exist_ok=True)
        save_npz(self.partial_path(i) / f"chunk_{len(episodes) // SAVE_EVERY - 1}.npz",
                 {**merge_episodes(chunk), "episode_lengths": np.asarray([len(e["label"]) for e in chunk])})

    def partial(self, i: int) -> list[dict[str, np.ndarray]]:
        """The roll-outs ``save_partial`` kept of iteration ``i``, one dict per episode, up to the
        first chunk missing or cut."""
        episodes = []
        for k in range(10**6):
            data = load_npz(self.partial_path(i) / f"chunk_{k}.npz")
            if data is None or "episode_lengths" not in data:
                return episodes
            episodes += split_episodes(data)

    def model_path(self, i: int) -> Path:
        return self.out / "iterations" / f"model_{i}.zip"

    def state_path(self, i: int) -> Path:
        return self.out / "iterations" / f"state_{i}.pt"

    def write_state(self, i: int, optimiser: torch.optim.Optimizer, generator: torch.Generator,
                    status: dict) -> None:
        """What the fit after iteration ``i`` goes on from besides the weights (Adam's moments and step
        counts, the batch order's generator), and the status it ends with (``status`` recovers an
        unreadable ``status.json``)."""
        state = {"optimiser": optimiser.state_dict(), "generator": generator.get_state(), "status": status}
        write_atomically(self.state_path(i), lambda f: torch.save(state, f))

    def training_state(self, i: int) -> dict | None:
        """``write_state``'s dict of iteration ``i``; None if there is no file (a run from before they
        were written), ``SystemExit`` naming it if it is not a whole one."""
        path = self.state_path(i)
        if not path.exists():
            return None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            if not isinstance(state, dict) or not {"optimiser", "generator", "status"} <= set(state):
                raise ValueError(f"holds a {type(state).__name__} without optimiser, generator and status")
        except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as error:
            raise SystemExit(f"error: cannot resume: {path} is not a whole training state ({first_line(error)}): "
                             "delete it to resume with a fresh optimiser (the weights then differ from an "
                             "uninterrupted run's), or start afresh with --overwrite") from None
        return state

    def status(self) -> dict:
        """``status.json`` (a new run's if there is none). One that does not parse (cut by a disk fault
        or a copy, or written in place by an older version) is taken, with a warning naming it, from
        the newest iteration whose model and state file are whole; ``SystemExit`` naming it if none is."""
        path = self.out / "status.json"
        if not path.exists():
            return dict(NEW_STATUS, history=[])
        try:
            status = json.loads(path.read_text())
            if not isinstance(status, dict) or not {"iterations_done", "history"} <= set(status):
                raise ValueError(f"holds a {type(status).__name__} without iterations_done and history")
            return status
        except (OSError, ValueError) as error:
            problem = f"{type(error).__name__}: {error}"
        found = sorted((int(p.stem.rpartition("_")[2]) for p in (self.out / "iterations").glob("state_*.pt")
                        if p.stem.rpartition("_")[2].isdigit()), reverse=True)
        for i in found:
            state = self.training_state(i)
            if not zip_problem(self.model_path(i)) and state["status"].get("iterations_done") == i + 1:
                warnings.warn(f"{path} is unreadable ({problem}): resuming after iteration {i}, as "
                              f"{self.state_path(i)} records it", stacklevel=2)
                return state["status"]
        raise SystemExit(f"error: cannot resume: {path} is unreadable ({problem}) and no iteration's state file "
                         f"({self.out / 'iterations'}/state_<i>.pt) holds a copy: start afresh with --overwrite")

    def write_status(self, status: dict) -> None:
        write_json_atomically(self.out / "status.json", status)

    def write_eval(self, history: list[dict]) -> None:
        def write(f):
            lines = ["iteration,timesteps,scenario,success_rate"]
            lines += [f"{h['iteration']},{h['timesteps']},{name},{rate}"
                      for h in history for name, rate in h["eval_success"].items()]
            f.write(("\n".join(lines) + "\n").encode())
        write_atomically(self.out / "eval.csv", write)


def train(config: DaggerConfig, resume: bool = False, argv: list[str] | None = None):
    """Run (or resume) DAgger; returns the final learner (an SB3 DQN).

    One run at a time per ``out_dir`` (``claim_folder``); ``NonFiniteTraining`` if a fit leaves a
    NaN (``check_fit``).

    :param argv: the command-line words that gave ``config`` (recorded; default ``sys.argv[1:]``)."""
    torch.set_num_threads(1)
    run = DaggerRun(config)
    with claim_folder(run.out, "--out-dir"):
        return _train(config, run, resume, argv)


def _train(config: DaggerConfig, run: DaggerRun, resume: bool, argv):
    from stable_baselines3 import DQN

    from agents.training.curves import plot_learning_curves

    remove_stale_temporaries(run.out, run.out / "data", run.out / "iterations",  # what a kill left of a write
                             *(run.out / "data").glob("*.partial"))
    status = run.status() if resume else dict(NEW_STATUS, history=[])
    done = status["iterations_done"]
    initial = None
    if config.init and not done:
        # a bad --init fails now; its network is the run's (weights loaded into another
        # NetworkConfig, e.g. another goal scale, would act otherwise)
        from agents.model_files import load_sb3_model
        from agents.training.runs import prior_network

        initial = load_sb3_model("prior", config.init, option="--init")
        config = replace(config, network=prior_network(initial))
    if resume and done and zip_problem(run.model_path(done - 1)):
        raise SystemExit(f"error: cannot resume: {run.model_path(done - 1)} is not a whole model zip "
                         f"({zip_problem(run.model_path(done - 1))})")
    # every file the continuation reads, checked before anything is written
    state = run.training_state(done - 1) if done else None
    data = [finished_data(run, i) for i in range(done)]
    record = {**asdict(config), "algorithm": "dagger",
              "command": shlex.join(["python", "-m", "agents.training.train_dagger",
                                     *(sys.argv[1:] if argv is None else argv)])}
    write_json_atomically(run.out / "config.json", record)
    if done:  # (a status.json recovered from a state file is whole again before any iteration runs)
        run.write_status(status)
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    model = new_prior(env, config.seed, config.learning_rate, config.network)
    optimiser = torch.optim.Adam(model.policy.q_net.parameters(), lr=config.learning_rate)
    generator = torch.Generator().manual_seed(config.seed)
    if initial is not None:
        model.policy.load_state_dict(initial.policy.state_dict())
        print(f"learner starts from {config.init}", file=sys.stderr)
    if done:
        model.policy.load_state_dict(DQN.load(run.model_path(done - 1), device="cpu").policy.state_dict())
        if state is None:
            warnings.warn(f"{run.state_path(done - 1)} is missing (a run from before it was saved): Adam starts "
                          "afresh and the batch order anew, so the weights differ from an uninterrupted run's",
                          stacklevel=2)
        else:
            optimiser.load_state_dict(state["optimiser"])
            for group in optimiser.param_groups:  # a --learning-rate given with --resume is the one used
                group["lr"] = config.learning_rate
            generator.set_state(state["generator"])
        print(f"resumed after iteration {done - 1} ({status['timesteps']} labelled states)", file=sys.stderr)
    extra = load_extra_data(config.extra_data, run.out, config.teacher)
    for i in tqdm(range(done, config.iterations), desc="DAgger iterations", file=sys.stderr,
                  initial=done, total=config.iterations):
        start = time.time()
        collected = load_npz(run.data_path(i)) if resume else None  # collected before a kill
        if collected is None:
            learner = str(run.model_path(i - 1)) if i else (config.init or None)
            collected = collect(config, i, learner, run, resume)
            save_npz(run.data_path(i), collected)
            shutil.rmtree(run.partial_path(i), ignore_errors=True)
        data.append(collected)
        observations = {k: np.concatenate([d[k] for d in data + extra]) for k in OBSERVATION_KEYS}
        labels = np.concatenate([fit_targets(d, config.teacher, run.data_path(j)) for j, d in enumerate(data)]
                                + [d["label"] for d in extra])
        epochs = max(1, round(config.updates / math.ceil(len(labels) / config.batch_size)))
        fit = fit_labels(model, observations, labels, epochs, config.batch_size, optimiser, generator,
                         desc=f"iteration {i} epochs")
        check_fit(model, fit, i, run)
        write_atomically(run.model_path(i), model.save)
        evaluation = evaluate_learner(model, config.eval_episodes, config.evaluated()) if config.eval_episodes else {}
        status["history"].append({
            "iteration": i, "beta": beta(config, i), "timesteps": int(len(labels)),
            "states_this_iteration": int(len(collected["label"])),
            "rollout_success": float(collected["success"].mean()),
            "expert_share": float(collected["expert_executed"].mean()),
            "extra_states": int(sum(len(d["label"]) for d in extra)),
            "epochs": epochs, "command": record["command"], "loss": fit[-1]["loss"], "accuracy": fit[-1]["accuracy"],
            "eval_success": evaluation,
            "wall_time_s": round(time.time() - start, 1)})
        status.update(iterations_done=i + 1, timesteps=int(len(labels)),
                      wall_time_s=round(status["wall_time_s"] + time.time() - start, 1))
        run.write_state(i, optimiser, generator, status)  # before status.json counts iteration i done
        write_atomically(run.out / "final_model.zip", model.save)
        run.write_eval(status["history"])
        run.write_status(status)
        if evaluation:
            plot_learning_curves(run.out, run.out / "learning_curves.png")
            tqdm.write(f"iteration {i}: {len(labels)} states, held-out success "
                       + " ".join(f"{k} {v:.0%}" for k, v in evaluation.items()), file=sys.stderr)
    env.close()
    return model


def check_fit(model, fit: list[dict], iteration: int, run: DaggerRun) -> None:
    """``NonFiniteTraining`` if the fit of ``iteration`` left a NaN loss or parameter (the models of
    the iterations before are kept; nothing of this one is saved)."""
    from agents.training.runs import non_finite

    problem = f"its loss is {fit[-1]['loss']}" if fit and not math.isfinite(fit[-1]["loss"]) else non_finite(model)
    if problem:
        kept = run.model_path(iteration - 1) if iteration else None
        raise NonFiniteTraining(f"DAgger stopped in iteration {iteration}: the learner is not finite ({problem}); "
                                + (f"{kept} is the last good model" if kept else "no model was saved")
                                + ". Lower --learning-rate")


def make_parser() -> argparse.ArgumentParser:
    return resumable_parser(DaggerConfig(), "continue after the last finished iteration", __doc__.splitlines()[0])


def main(argv=None) -> None:
    from agents.model_files import model_errors_exit

    config, resume, _ = parse_run(make_parser(), DaggerConfig, "dagger", argv)
    with model_errors_exit(), run_errors_exit():  # a bad --init: a usage error naming it, not a traceback
        train(config, resume=resume, argv=argv)


if __name__ == "__main__":
    main()
