"""The SB3 trainer of the DQN prior and the SAC baseline: config, vectorised envs, callbacks
(checkpoints, per-scenario evaluation, learning curves), resume. ``agents.training.train_prior``
(DQN) and ``agents.training.train_sac`` (SAC) are thin wrappers around ``main``; what every
trainer's run shares (history files, the non-finite stop) is ``agents.training.runs``.

Replay ratio instead of the literal ``train_freq``: the paper trains with 40 envs, batch 1024
and (SB3's default) one gradient step every 4 vec steps, i.e. ``1024 / (40 * 4) = 6.4`` sampled
transitions per collected one. This machine runs few envs and smaller batches, so the config
fixes that ratio and derives how often to take a gradient step.

A kill -9 at any moment leaves a run that ``--resume`` continues (``agents.training.state_files``):
state files are written atomically, one run at a time holds ``--out-dir``, checkpoints are taken
where a checkpoint of N steps holds N transitions, ``eval.csv`` rows after the resumed checkpoint are
dropped (not written twice), and a model that becomes NaN stops the run (``NonFiniteTraining``) with
its last good checkpoint kept and no final model written.
"""

from __future__ import annotations

import argparse
import copy
import os
import pickle
import re
import shlex
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import gymnasium
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import holo_env
from agents.training.resume import parse_run, resumable_parser
from agents.networks.policy import NetworkConfig, policy_kwargs
from agents.training.runs import (EVAL_COLUMNS, BufferTooLarge, NonFiniteTraining, append_session, check_network, initial_prior,
                                  non_finite, prior_network, read_status, run_errors_exit, trim_history, zip_problem)
from agents.training.state_files import (append_line, claim_folder, remove_stale_temporaries, write_atomically, write_json_atomically)
from holo_env.validation import check_choice, check_int, check_real

CHECKPOINT_PATTERN = re.compile(r"checkpoint_(\d+)_steps\.zip$")
SESSION_PATTERN = re.compile(r"session_(\d+)$")
LEGACY_BUFFER = "replay_buffer.pkl"  # the single buffer of runs from before one buffer per checkpoint, rewritten in place
# the arrays of an SB3 ReplayBuffer / DictReplayBuffer (the two observation ones are dicts in the latter)
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


@dataclass
class TrainConfig:
    """One training run. Paper values unless the comment says why not; the defaults are DQN's
    (the prior), ``default_config("sac")`` gives SAC's (``SAC_DEFAULTS``)."""

    algorithm: str = "dqn"  # "dqn" (high-level prior) or "sac" (low-level baseline)
    env_id: str = "holo/MultiScenario-v0"  # Gymnasium id of the training env
    total_steps: int = 7_000_000  # [env steps] in all (paper); a run here is stopped far earlier (see training.md)
    n_envs: int = 8  # parallel envs (paper 40: 2 cores here)
    vec_env: str = "dummy"  # "dummy" or "subproc"; on 2 cores the env is cheap enough that IPC costs more
    seed: int = 0  # random seed of the model and the envs (env i gets seed + i)
    out_dir: str = "runs/prior"  # checkpoints, logs, eval.csv and the final model
    device: str = "cpu"  # torch device of the networks
    buffer_size: int = 200_000  # [transitions] paper 0.5M: at ~13 KB per transition that is 6.7 GB; 200k is 2.7 GB
    batch_size: int = 1024  # transitions per gradient step (paper)
    learning_rate: float = 3e-4  # Adam's step size
    gamma: float = 0.99  # discount factor
    replay_ratio: float = 6.4  # sampled / collected transitions, the paper's (see module docstring)
    learning_starts: int = 10_000  # [env steps] collected before the first gradient step
    exploration_fraction: float = 0.2  # DQN: share of the training over which epsilon decays to its final value
    exploration_initial_eps: float = 1.0  # DQN: epsilon at the start (SB3's); lower it to fine-tune an --init prior
    exploration_final_eps: float = 0.05  # DQN: epsilon after the decay
    target_update_interval: int = 10_000  # DQN: [env steps] between target network updates, SB3's default
    checkpoint_every: int = 100_000  # [env steps] between checkpoints (model + the buffer's filled rows: ~13 KB each)
    eval_every: int = 50_000  # [env steps] between evaluations on every scenario (eval.csv)
    eval_episodes: int = 10  # per scenario and evaluation (0: no evaluation)
    ent_coef: str = "auto"  # SAC: entropy coefficient, a number or SB3's "auto" / "auto_<initial value>" (tuned)
    target_entropy: str = "auto"  # SAC: entropy the tuned coefficient aims at; "auto" is SB3's -dim(action) = -2
    max_wall_time_s: float = 0.0  # [s] stop (checkpoint and final model saved) once the run has trained this long; 0: no limit
    torch_threads: int = 1  # torch.set_num_threads
    init: str = ""  # DQN only: start from this model's network (e.g. the BC prior, agents.training.train_bc)
    keep_prior: str = ""
    """DQN with --init: keep the init's greedy actions while fine-tuning (agents.training.keep_prior): "margin"
    (DQfD's large-margin loss on the expert labels of --demo-data), "bc" (cross-entropy to the init's greedy actions
    on those states); "": plain DQN, which forgets a DAgger init within a few thousand updates"""
    demo_data: tuple[str, ...] = ()
    """DAgger data sets (RUN_DIR or RUN_DIR:A-B, as train_dagger --extra-data) that --keep-prior is taken on; with
    --init, also where agreement.csv measures the agreement with the init (and the init is evaluated at step 0)"""
    keep_prior_weight: float = 1.0  # lambda of the --keep-prior term against the TD loss: DQfD's lambda_2 = 1 (Hester et al. 2018)
    keep_prior_margin: float = 0.8  # --keep-prior margin: l(a_E, a) for a != a_E [Q units], DQfD's 0.8
    keep_prior_decay_steps: int = 0  # [env steps] lambda falls linearly to 0 over these (0: constant, as in DQfD)
    keep_prior_batch_size: int = 256  # demonstration states per gradient step (DAgger's batch, train_dagger)
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self):
        """Every number checked (finite, in range) before a run starts: ``ValueError`` naming the field."""
        check_choice("TrainConfig", "algorithm", self.algorithm, ("dqn", "sac"))
        check_choice("TrainConfig", "vec_env", self.vec_env, ("subproc", "dummy"))
        for name in ("total_steps", "n_envs", "buffer_size", "batch_size", "checkpoint_every", "eval_every",
                     "target_update_interval", "torch_threads"):
            check_int("TrainConfig", name, getattr(self, name), 1, 10**12)
        check_int("TrainConfig", "n_envs", self.n_envs, 1, 1024)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"TrainConfig.batch_size ({self.batch_size}) must be at most buffer_size "
                             f"({self.buffer_size}): a batch is drawn from the replay buffer")
        check_int("TrainConfig", "torch_threads", self.torch_threads, 1, 1024)
        check_int("TrainConfig", "seed", self.seed, 0, 2**32 - 1 - self.n_envs)  # env i gets seed + i
        check_int("TrainConfig", "learning_starts", self.learning_starts, 0, 10**12)
        check_int("TrainConfig", "eval_episodes", self.eval_episodes, 0, 1000)  # 0: no evaluation
        check_real("TrainConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)
        check_real("TrainConfig", "gamma", self.gamma, 0.0, 1.0)
        # (above 1e4 each vec step would take billions of gradient steps: a run that never ends, silently)
        check_real("TrainConfig", "replay_ratio", self.replay_ratio, 0.0, 1e4, low_open=True,
                   hint="sampled per collected transition")
        check_real("TrainConfig", "max_wall_time_s", self.max_wall_time_s, 0.0, unit="[s] (0: no limit)")
        for name in ("exploration_fraction", "exploration_initial_eps", "exploration_final_eps"):
            check_real("TrainConfig", name, getattr(self, name), 0.0, 1.0)
        coefficient = self.ent_coef.removeprefix("auto").removeprefix("_") if self.ent_coef.startswith("auto") \
            else self.ent_coef
        if coefficient and not (_is_number(coefficient) and 0 < float(coefficient) < float("inf")):
            raise ValueError(f"TrainConfig.ent_coef must be a finite number > 0, 'auto' or 'auto_<initial value "
                             f"> 0>', got {self.ent_coef!r}")
        if self.target_entropy != "auto" and not (_is_number(self.target_entropy)
                                                  and abs(float(self.target_entropy)) < float("inf")):
            raise ValueError(f"TrainConfig.target_entropy must be 'auto' or a finite number, got {self.target_entropy!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"TrainConfig.device is {self.device!r} but CUDA is not available; use 'cpu'")
        holo_ids = sorted(env_id for env_id in gymnasium.registry if env_id.startswith("holo/"))
        if self.env_id not in holo_ids:  # the trainers drive holo's observation and action interfaces
            raise ValueError(f"TrainConfig.env_id must be one of holo's registered envs ({', '.join(holo_ids)}), "
                             f"got {self.env_id!r}")
        if self.init and self.algorithm != "dqn":
            raise ValueError(f"TrainConfig.init is for DQN priors only (SAC starts from scratch), got {self.init!r}")
        check_network("TrainConfig", self.network)
        self._check_keep_prior()

    def _check_keep_prior(self) -> None:
        from agents.training.keep_prior import KEEP_PRIOR_MODES

        check_choice("TrainConfig", "keep_prior", self.keep_prior, ("", *KEEP_PRIOR_MODES))
        check_real("TrainConfig", "keep_prior_weight", self.keep_prior_weight, 0.0, 1e6, low_open=True)
        check_real("TrainConfig", "keep_prior_margin", self.keep_prior_margin, 0.0, 1e6)
        check_int("TrainConfig", "keep_prior_decay_steps", self.keep_prior_decay_steps, 0, 10**12)
        check_int("TrainConfig", "keep_prior_batch_size", self.keep_prior_batch_size, 1, 10**6)
        if (self.keep_prior or self.demo_data) and not (self.algorithm == "dqn" and self.init):
            name = "keep_prior" if self.keep_prior else "demo_data"
            raise ValueError(f"TrainConfig.{name} needs a DQN run from a prior (--init PRIOR.zip), got algorithm "
                             f"{self.algorithm!r} and init {self.init!r}")
        if self.keep_prior and not self.demo_data:
            raise ValueError(f"TrainConfig.keep_prior {self.keep_prior!r} needs demonstration states: add "
                             "--demo-data RUN_DIR (a DAgger run's data)")

    @property
    def action_type(self) -> str:
        return "high" if self.algorithm == "dqn" else "low"

    def gradient_schedule(self) -> tuple[int, int]:
        """``(train_freq, gradient_steps)`` in vec steps that realise ``replay_ratio``: sampled per
        collected transition is ``batch_size * gradient_steps / (train_freq * n_envs)``. Both are
        whole numbers, so the gradient steps per vec step (``replay_ratio * n_envs / batch_size``)
        are rounded to the nearest integer when >= 1, else the vec steps per gradient step are."""
        per_vec_step = self.replay_ratio * self.n_envs / self.batch_size  # gradient steps per vec step
        if per_vec_step >= 1:
            return 1, int(round(per_vec_step))
        return max(1, int(round(1 / per_vec_step))), 1


def new_monitor_session(out_dir: Path) -> Path:
    """``<out_dir>/monitor/session_<n>``, ``n`` one past the last: SB3's Monitor rewrites its file, so
    each session (a run or a resume) writes its own and ``agents.training.curves`` merges them in order."""
    sessions = [int(m.group(1)) for p in (Path(out_dir) / "monitor").glob("session_*")
                if (m := SESSION_PATTERN.search(p.name))]
    return Path(out_dir) / "monitor" / f"session_{max(sessions, default=0) + 1}"


def make_envs(config: TrainConfig, monitor_dir: Path | None = None):
    """The vectorised training envs, their SB3 monitor files in ``monitor_dir`` (default: a new session)."""
    kwargs = {"action_type": config.action_type}
    cls = SubprocVecEnv if config.vec_env == "subproc" and config.n_envs > 1 else DummyVecEnv
    monitor = {"info_keywords": ("is_success", "scenario")}
    monitor_dir = new_monitor_session(Path(config.out_dir)) if monitor_dir is None else monitor_dir
    return make_vec_env(config.env_id, n_envs=config.n_envs, seed=config.seed, vec_env_cls=cls,
                        env_kwargs=kwargs, monitor_dir=str(monitor_dir), monitor_kwargs=monitor)


def make_model(config: TrainConfig, env):
    from stable_baselines3 import SAC

    train_freq, gradient_steps = config.gradient_schedule()
    common = dict(learning_rate=config.learning_rate, buffer_size=config.buffer_size,
                  batch_size=config.batch_size, gamma=config.gamma, learning_starts=config.learning_starts,
                  train_freq=train_freq, gradient_steps=gradient_steps, seed=config.seed, device=config.device,
                  policy_kwargs=policy_kwargs(config.network), tensorboard_log=str(Path(config.out_dir) / "tb"),
                  verbose=0)
    if config.algorithm == "dqn":
        model = dqn_class(config)("MultiInputPolicy", env, exploration_fraction=config.exploration_fraction,
                    exploration_initial_eps=config.exploration_initial_eps,
                    exploration_final_eps=config.exploration_final_eps,
                    # in env steps: SB3 divides by n_envs itself (DQN._on_step)
                    target_update_interval=config.target_update_interval, **common)
        if config.init:
            model.policy.load_state_dict(initial_prior(config).policy.state_dict())
        return model
    return SAC("MultiInputPolicy", env, ent_coef=sb3_number(config.ent_coef),
               target_entropy=sb3_number(config.target_entropy), **common)


def dqn_class(config: TrainConfig):
    """SB3's DQN, or with ``--keep-prior`` its subclass that adds the keep-prior term (``KeepPriorDQN``)."""
    from stable_baselines3 import DQN

    from agents.training.keep_prior import KeepPriorDQN

    return KeepPriorDQN if config.keep_prior else DQN


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def sb3_number(text: str) -> float | str:
    """``"0.1"`` -> 0.1; SB3's words (``"auto"``, ``"auto_0.1"``) are passed on as they are."""
    try:
        return float(text)
    except ValueError:
        return text


def checkpoints(out_dir: Path) -> list[tuple[Path, int]]:
    """Every ``(checkpoint zip, steps)`` in ``<out_dir>/checkpoints``, newest first, whole or not."""
    found = [(p, int(m.group(1))) for p in (Path(out_dir) / "checkpoints").glob("checkpoint_*_steps.zip")
             if (m := CHECKPOINT_PATTERN.search(p.name))]
    return sorted(found, key=lambda x: x[1], reverse=True)


def whole_checkpoints(out_dir: Path):
    """``(checkpoint zip, steps)`` newest first, only those whose model zip is whole; a truncated or
    corrupt one is skipped with a warning naming it (lazily: the newest whole one is found first)."""
    for path, steps in checkpoints(out_dir):
        problem = zip_problem(path)
        if not problem:
            yield path, steps
        else:
            warnings.warn(f"skipping checkpoint {path}: not a whole model zip ({problem})", stacklevel=3)


def latest_checkpoint(out_dir: Path) -> tuple[Path, int] | None:
    """The newest checkpoint whose model zip is whole (``whole_checkpoints``)."""
    return next(whole_checkpoints(out_dir), None)


def buffer_path(directory: Path, steps: int) -> Path:
    """The replay buffer saved with ``checkpoint_<steps>_steps.zip``."""
    return Path(directory) / f"replay_buffer_{steps}.pkl"


def _map_arrays(buffer, function) -> None:
    """Replace each array of ``buffer`` (an SB3 ReplayBuffer, dict observations too) by ``function(array)``."""
    for name in BUFFER_ARRAYS:
        value = getattr(buffer, name, None)  # no next_observations with optimize_memory_usage
        if isinstance(value, dict):
            setattr(buffer, name, {key: function(array) for key, array in value.items()})
        elif value is not None:
            setattr(buffer, name, function(value))


def save_replay_buffer(buffer, file) -> None:
    """Pickle ``buffer`` with its filled rows only: SB3 preallocates ``buffer_size`` rows, so a pickle
    of the whole would be GBs of zeros (2.7 GB at 200k transitions, however few were collected)."""
    if buffer.full:
        rows = buffer.buffer_size
    else:  # with optimize_memory_usage, row pos holds the next observation of the last transition
        rows = min(buffer.pos + int(getattr(buffer, "optimize_memory_usage", False)), buffer.buffer_size)
    if rows < buffer.buffer_size:
        buffer = copy.copy(buffer)  # a shallow copy with views of the rows: the live buffer is left alone
        _map_arrays(buffer, lambda array: array[:rows])
    pickle.dump(buffer, file, protocol=pickle.HIGHEST_PROTOCOL)


def load_replay_buffer(model, path: Path) -> None:
    """Give ``model`` the buffer ``save_replay_buffer`` (or SB3's ``save_replay_buffer``) wrote to
    ``path``, its arrays back to their preallocated ``buffer_size`` rows; ``pos`` and ``full`` as saved."""
    from stable_baselines3.common.buffers import ReplayBuffer

    with Path(path).open("rb") as f:
        buffer = pickle.load(f)
    if not isinstance(buffer, ReplayBuffer):
        raise ValueError(f"{path} holds a {type(buffer).__name__}, not an SB3 ReplayBuffer")
    if buffer.n_envs != model.n_envs:
        raise ValueError(f"{path} was collected by {buffer.n_envs} envs, the model now runs {model.n_envs}: "
                         f"resume with --n-envs {buffer.n_envs}")
    rows = len(buffer.actions)
    if rows < buffer.buffer_size:
        def expand(array):
            whole = np.zeros((buffer.buffer_size, *array.shape[1:]), dtype=array.dtype)
            whole[:rows] = array
            return whole

        _map_arrays(buffer, expand)
    # what SB3's OffPolicyAlgorithm.load_replay_buffer does besides unpickling (no HER here)
    if not hasattr(buffer, "handle_timeout_termination"):  # pickled by SB3 < 2.1
        buffer.handle_timeout_termination = False
        buffer.timeouts = np.zeros_like(buffer.dones)
    buffer.device = model.device
    model.replay_buffer = buffer


def resume_checkpoint(config: TrainConfig, env):
    """``(model, checkpoint, buffer)`` from the newest checkpoint whose model zip and replay buffer
    are whole (a truncated one is skipped with a warning naming it); failing that, the newest whole
    model with no buffer (``buffer`` None, with a warning). None without a whole checkpoint."""
    from stable_baselines3 import SAC

    cls = dqn_class(config) if config.algorithm == "dqn" else SAC
    directory = Path(config.out_dir) / "checkpoints"
    whole = list(whole_checkpoints(Path(config.out_dir)))
    for i, (path, steps) in enumerate(whole):
        # a run from before one buffer per checkpoint has one, written after its newest checkpoint
        for buffer in [buffer_path(directory, steps)] + ([directory / LEGACY_BUFFER] if i == 0 else []):
            if not buffer.exists():
                continue
            model = cls.load(path, env=env, device=config.device)
            try:
                load_replay_buffer(model, buffer)
            except Exception as error:  # noqa: BLE001 (a truncated pickle fails in many ways)
                warnings.warn(f"skipping replay buffer {buffer}: it does not load ({type(error).__name__}: "
                              f"{error})", stacklevel=2)
                continue
            return model, path, buffer
    if not whole:
        return None
    path = whole[0][0]
    warnings.warn(f"resuming from {path} without a replay buffer (no whole one in {directory}): training "
                  "restarts from an empty buffer", stacklevel=2)
    return cls.load(path, env=env, device=config.device), path, None


def evaluate(model, config: TrainConfig, episodes: int, seed: int = 10_000) -> dict[str, dict[str, float]]:
    """Success rate and mean return per scenario over ``episodes`` seeded episodes each (deterministic),
    on the traffic profile of the training env (``holo/*-PaperTraffic-v0``: the paper profile)."""
    from agents.training.evaluate import run_episodes

    policy = lambda obs, rng: model.predict(obs, deterministic=True)[0]  # noqa: E731
    profile = {"traffic_profile": "paper"} if config.env_id in holo_env.PAPER_TRAFFIC_IDS else {}
    return {name: dict(zip(("success_rate", "mean_return"),
                           run_episodes(policy, name, episodes, seed, config.action_type, profile).values()))
            for name in holo_env.SCENARIOS}


class TrainingCallback(BaseCallback):
    """Periodic checkpoints (model + replay buffer), per-scenario evaluation to ``eval.csv``,
    the learning-curve plot, and a ``status.json`` of where the run stands.

    Checkpoints and evaluations are taken at the start of a roll-out: SB3 stores a step's
    transitions after ``_on_step`` and trains after the roll-out, so only there does a checkpoint of
    N steps hold N transitions and the gradient steps taken on them (a resume then loses none).
    There too the model is checked (``non_finite``): a NaN stops the run with ``NonFiniteTraining``
    before it reaches a checkpoint."""

    def __init__(self, config: TrainConfig, demos=None):
        super().__init__()
        self.config, self.demos = config, demos  # demos: agents.training.keep_prior.Demonstrations, for agreement.csv
        self.out = Path(config.out_dir)
        self._next_checkpoint = self._next_eval = 0
        self._last_checkpoint = -1
        self._start = time.time()
        self._previous_wall = read_status(self.out).get("wall_time_s", 0.0)

    def _on_training_start(self) -> None:
        done = self._last_checkpoint = self.model.num_timesteps  # resumed from its checkpoint, or 0
        self._next_checkpoint = (done // self.config.checkpoint_every + 1) * self.config.checkpoint_every
        self._next_eval = (done // self.config.eval_every + 1) * self.config.eval_every
        if self.demos is not None and done == 0:  # the init: the curves' first point
            self.record_evaluation(0)

    def _on_rollout_start(self) -> None:
        steps = self.model.num_timesteps
        self.check_finite(steps)
        if steps >= self._next_eval:
            self._next_eval = (steps // self.config.eval_every + 1) * self.config.eval_every
            self.record_evaluation(steps)
        if steps >= self._next_checkpoint:
            self._next_checkpoint = (steps // self.config.checkpoint_every + 1) * self.config.checkpoint_every
            self.save_checkpoint(steps)

    def _on_step(self) -> bool:
        # False stops model.learn; _on_training_end then checkpoints where it stopped
        return not (self.config.max_wall_time_s and self.wall_time() >= self.config.max_wall_time_s)

    def check_finite(self, steps: int) -> None:
        problem = non_finite(self.model)
        if problem:
            last = latest_checkpoint(self.out)
            kept = f"the last good checkpoint, {last[0]} ({last[1]} steps), is kept" if last else "no checkpoint yet"
            raise NonFiniteTraining(f"training stopped at {steps} steps: the model is not finite ({problem}); {kept}. "
                                    "Lower --learning-rate, or check --gamma and the rewards")

    def wall_time(self) -> float:
        """[s] the run's training time over all its sessions (status.json's ``wall_time_s``)."""
        return self._previous_wall + time.time() - self._start

    def _on_training_end(self) -> None:
        # the evaluation due at the last step, and a last checkpoint where training stopped, so that
        # resuming to a larger total loses nothing
        steps = self.model.num_timesteps
        self.check_finite(steps)
        if steps >= self._next_eval:
            self.record_evaluation(steps)
        if steps != self._last_checkpoint:
            self.save_checkpoint(steps)

    def save_checkpoint(self, steps: int) -> None:
        directory = self.out / "checkpoints"
        directory.mkdir(parents=True, exist_ok=True)
        buffer = None
        if getattr(self.model, "replay_buffer", None) is not None:
            # the buffer before the model: a whole checkpoint zip then always has its whole buffer
            buffer = buffer_path(directory, steps)
            write_atomically(buffer, lambda f: save_replay_buffer(self.model.replay_buffer, f))
        write_atomically(directory / f"checkpoint_{steps}_steps.zip", self.model.save)
        self._last_checkpoint = steps
        if buffer is not None:  # the older buffers only now that this checkpoint is whole (GBs each)
            for old in [*directory.glob("replay_buffer_*.pkl"), directory / LEGACY_BUFFER]:
                if old != buffer:
                    old.unlink(missing_ok=True)
        for old, n in [(p, int(m.group(1))) for p in directory.glob("checkpoint_*_steps.zip")
                       if (m := CHECKPOINT_PATTERN.search(p.name))]:
            if n < steps - 2 * self.config.checkpoint_every:
                old.unlink()  # keep the last few
        self._write_status(steps, buffer)

    def record_evaluation(self, steps: int) -> None:
        """``eval.csv``'s rows of ``steps`` (with ``--eval-episodes`` above 0) and ``agreement.csv``'s (with ``--demo-data``)."""
        if self.demos is not None:
            self.record_agreement(steps)
        if self.config.eval_episodes:
            self.record_success(steps)

    def record_agreement(self, steps: int) -> None:
        from agents.training.keep_prior import AGREEMENT_COLUMNS

        with_init, with_labels = self.demos.agreement(self.model.policy.q_net)
        keeper = getattr(self.model, "keeper", None)
        weight = keeper.weight_at(steps) if keeper is not None else 0.0
        path = self.out / "agreement.csv"
        header = [] if path.exists() else [",".join(AGREEMENT_COLUMNS)]
        append_line(path, "\n".join([*header, f"{steps},{with_init:.4f},{with_labels:.4f},{weight:g}"]))
        self.logger.record("keep_prior/agreement_with_init", with_init)

    def record_success(self, steps: int) -> None:
        results = evaluate(self.model, self.config, self.config.eval_episodes)
        path = self.out / "eval.csv"
        new = not path.exists()
        # wall_time_s (the run's, over its sessions, evaluations included): runs written before it have none
        header = EVAL_COLUMNS if new else path.read_text().splitlines()[0].split(",")
        wall = round(self.wall_time(), 1)
        lines = [",".join(EVAL_COLUMNS)] if new else []
        for name, r in results.items():
            row = [steps, name, r["success_rate"], r["mean_return"], self.config.eval_episodes, wall]
            lines.append(",".join(map(str, row[:len(header)])))
            self.logger.record(f"eval/success_{name}", r["success_rate"])
        append_line(path, "\n".join(lines))  # one write: a kill leaves all the rows or a torn last one
        overall = float(np.mean([r["success_rate"] for r in results.values()]))
        self.logger.record("eval/success_overall", overall)
        from agents.training.curves import plot_learning_curves

        plot_learning_curves(self.out, self.out / "learning_curves.png")

    def _write_status(self, steps: int, buffer: Path | None = None) -> None:
        status = {"timesteps": steps, "total_steps": self.config.total_steps,
                  "wall_time_s": round(self.wall_time(), 1),
                  "checkpoint": f"checkpoints/checkpoint_{steps}_steps.zip"}
        if buffer is not None:
            status["replay_buffer"] = f"checkpoints/{buffer.name}"
        write_json_atomically(self.out / "status.json", status)


def train(config: TrainConfig, resume: bool = False, progress_bar: bool = True, argv: list[str] | None = None):
    """Train (or resume) and save ``final_model.zip`` in ``config.out_dir``. Returns the model.

    One run at a time per ``out_dir`` (``claim_folder``: a second is refused). ``NonFiniteTraining``
    if the model becomes NaN; its last good checkpoint is kept, no final model is written.

    :param argv: the command-line words that gave ``config`` (recorded; default ``sys.argv[1:]``)."""
    torch.set_num_threads(config.torch_threads)
    check_buffer_memory(config)
    if config.init and config.algorithm == "dqn" and not resume:
        # a bad --init fails now, not after the envs are built; its network is the run's (the goal
        # scale is no parameter: weights loaded into another NetworkConfig would act otherwise)
        config = replace(config, network=prior_network(initial_prior(config)))
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with claim_folder(out, "--out-dir"):
        return _train(config, resume, progress_bar, argv, out)


def physical_memory_bytes() -> int:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_buffer_memory(config: TrainConfig) -> None:
    """``BufferTooLarge`` before any work if the replay buffer SB3 preallocates (``buffer_size`` rows of
    an observation, the next observation and the action) exceeds the physical memory: numpy's
    lazily zeroed pages would let the run start, and the kernel would kill it once the buffer fills."""
    env = gymnasium.make(config.env_id, action_type=config.action_type)
    spaces = env.observation_space.spaces.values() if isinstance(env.observation_space, gymnasium.spaces.Dict) \
        else [env.observation_space]
    row = 2 * sum(int(np.prod(space.shape)) * np.dtype(space.dtype).itemsize for space in spaces) \
        + int(np.prod(env.action_space.shape or (1,))) * 4 + 16  # + reward, done, timeout
    env.close()
    needed, have = config.buffer_size * row, physical_memory_bytes()
    if needed > have:
        raise BufferTooLarge(f"--buffer-size {config.buffer_size}: the replay buffer would take "
                             f"{needed / 2**30:,.1f} GiB ({row / 1024:.1f} KiB a transition), more than this "
                             f"machine's {have / 2**30:.1f} GiB of memory; at most {have // row:,} transitions fit")


def _train(config: TrainConfig, resume: bool, progress_bar: bool, argv, out: Path):
    # temporary files of a checkpoint that a kill interrupted (write_atomically): GBs of nothing
    remove_stale_temporaries(out, out / "checkpoints")
    session = new_monitor_session(out)
    env = make_envs(config, session)
    resumed = resume_checkpoint(config, env) if resume else None
    checkpoint = None
    if resumed is not None:
        model, checkpoint, buffer = resumed
        held = f"replay buffer {buffer.name} ({model.replay_buffer.size() * model.n_envs} transitions)" \
            if buffer is not None else "no replay buffer"
        print(f"resumed from {checkpoint} at {model.num_timesteps} steps, {held}")
    else:
        if resume:
            print(f"no checkpoint in {out / 'checkpoints'}: starting from scratch")
        model = make_model(config, env)
    # the history as the model has it: evaluations a killed session wrote after its checkpoint go
    # (a run started afresh keeps none: its step-0 rows are written again)
    trim_history(out / "eval.csv", model.num_timesteps if checkpoint is not None else -1)
    module = f"agents.training.train_{'prior' if config.algorithm == 'dqn' else 'sac'}"
    command = shlex.join(["python", "-m", module, *(sys.argv[1:] if argv is None else argv)])
    # where this session's monitor files start on the run's step axis (agents.training.curves), and
    # its command (a resumed run's shipped record lists every session's: agents.training.ship)
    write_json_atomically(session / "session.json", {
        "start_timesteps": model.num_timesteps, "resumed_from": str(checkpoint) if checkpoint else None,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "command": command})
    write_json_atomically(out / "config.json", {**asdict(config), "command": command}, default=str)
    from agents.training.keep_prior import attach

    demos = attach(config, model, out, resumed=checkpoint is not None)  # --demo-data, --keep-prior
    trim_history(out / "agreement.csv", model.num_timesteps if checkpoint is not None else -1)
    remaining = config.total_steps - model.num_timesteps
    start = time.time()
    if remaining > 0:
        model.learn(remaining, callback=CallbackList([TrainingCallback(config, demos)]), progress_bar=progress_bar,
                    reset_num_timesteps=checkpoint is None, tb_log_name=config.algorithm)
    write_atomically(out / "final_model.zip", model.save)
    append_session(out, model.num_timesteps, time.time() - start)
    env.close()
    return model


# SAC's own defaults, each chosen by runs on this machine (docs/training.md#the-sac-baseline says
# what DQN's schedule and SB3's entropy start did instead): batch 64, the entropy coefficient from
# 0.05 after 1k random steps, target entropy -6 (SB3's -2 is a steering noise of ~5 degrees), no
# image (each update several times cheaper), the goal scaled by 20 (a lane is 0.04 of the raw goal
# observation), and a quarter of a gradient step per env step, which beats one on a small machine's
# wall clock (studies/results/training_efficiency.md).
SAC_DEFAULTS = {"batch_size": 64, "replay_ratio": 16.0, "learning_starts": 1_000, "ent_coef": "auto_0.05",
                "target_entropy": "-6", "network": NetworkConfig(image_features=0, goal_input_scale=20.0)}


def default_config(algorithm: str) -> TrainConfig:
    """The CLI's defaults: ``TrainConfig``'s for DQN (writing to ``runs/prior``), with
    ``SAC_DEFAULTS`` for SAC (writing to ``runs/sac``)."""
    if algorithm == "sac":
        return TrainConfig(algorithm="sac", out_dir="runs/sac", **SAC_DEFAULTS)
    return TrainConfig(algorithm=algorithm, out_dir="runs/prior")


def make_parser(algorithm: str, description: str) -> argparse.ArgumentParser:
    """CLI: every ``TrainConfig`` field is an option (``--total-steps``, ``--n-envs``...)."""
    parser = resumable_parser(default_config(algorithm), "continue from the last checkpoint in --out-dir", description,
                              skip=("algorithm",))
    parser.add_argument("--no-progress-bar", action="store_true", help="no tqdm bar (e.g. when logging to a file)")
    return parser


def parse_config(algorithm: str, description: str, argv=None) -> tuple[TrainConfig, bool, bool]:
    """``(config, resume, progress_bar)`` from the command line (``make_parser``)."""
    config, resume, others = parse_run(make_parser(algorithm, description), TrainConfig, algorithm, argv,
                                       extra=("no_progress_bar",), fixed={"algorithm": algorithm})
    return config, resume, not others["no_progress_bar"]


def main(algorithm: str, description: str, argv=None) -> None:
    from agents.model_files import model_errors_exit

    config, resume, progress_bar = parse_config(algorithm, description, argv)
    with model_errors_exit(), run_errors_exit():  # a bad --init: a usage error naming it, not a traceback
        train(config, resume=resume, progress_bar=progress_bar, argv=argv)


__all__ = ["TrainConfig", "train", "evaluate", "latest_checkpoint", "resume_checkpoint", "save_replay_buffer",
           "load_replay_buffer", "main"]
