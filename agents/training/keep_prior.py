"""DQN fine-tuning of a meta-action prior that keeps what the prior knows (``train_prior --init
PRIOR --keep-prior margin|bc --demo-data RUN_DIR ...``; docs/training.md#keeping-the-prior---keep-prior-marginbc).

Why: a DAgger prior's Q-values are cross-entropy logits (a spread of ~28 between the best and the
worst meta-action), DQN's TD targets are returns of O(1-10), and plain ``--init`` fine-tuning
overwrites the logits within a few thousand updates (the shipped ``prior_dagger_dqn`` agreed with
its init on 23% of states after 90k updates, and reached 8% on the benchmark against 82%).

Each gradient step adds, on a batch of demonstration states (the expert-labelled DAgger data),
``weight(t) * J`` to SB3's TD loss, where ``t`` is the run's env step and ``weight`` falls
linearly from ``--keep-prior-weight`` to 0 over ``--keep-prior-decay-steps`` (0: constant):

- ``margin``: DQfD's large-margin loss (Hester et al. 2018, eq. 2) on the expert's labels ``a_E``,
  ``J = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` with ``l = margin`` for ``a != a_E``, else 0: the
  expert's action stays ``margin`` above the others, while the TD loss sets the values' scale;
- ``bc``: cross-entropy of the Q-values (as logits) to the *init's* greedy actions on the same
  states: a behaviour-cloning penalty towards the init policy.

The demonstrations are recorded in the run's folder when it starts (``demonstrations/``: the data
files with their state counts and SHA-256, and the init's greedy action on every state), and a
``--resume`` reads exactly those files again, so a DAgger run that has since written more iterations
does not change the resumed run's data; a file that changed is refused.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import DQN

from agents.training.state_files import write_atomically, write_json_atomically

KEEP_PRIOR_MODES = ("margin", "bc")
RECORD = "demonstrations"  # the run's folder of its demonstration record
AGREEMENT_STATES = 10_000  # [states] agreement.csv is measured on at most this many, evenly spaced
AGREEMENT_COLUMNS = ["timesteps", "agreement_with_init", "agreement_with_labels", "keep_prior_weight"]


def _digest(path: Path) -> str:
    sha = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()


@dataclass
class Demonstrations:
    """Expert-labelled states of DAgger runs, and the init prior's greedy action on each.

    :param observations: the Dict observation's tensors, ``kinematics (N, 10, 7)``, ``image (N, 1,
        80, 80)`` (uint8), ``goal (N, 2)``; ``labels``: the expert's meta-actions ``(N,)``;
        ``init_actions``: the init's greedy meta-actions ``(N,)``; ``files``: the record of the data
        files (``path``, ``states``, ``sha256``)."""

    observations: dict[str, torch.Tensor]
    labels: torch.Tensor
    init_actions: torch.Tensor
    files: list[dict]

    def __len__(self) -> int:
        return len(self.labels)

    def batch(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        return {key: value[index] for key, value in self.observations.items()}

    @torch.no_grad()
    def greedy(self, q_net, index: torch.Tensor, batch_size: int = 1024) -> torch.Tensor:
        """``q_net``'s greedy meta-actions on the states ``index`` ``(M,)``, in batches."""
        device = next(q_net.parameters()).device
        return torch.cat([q_net(self._on(self.batch(index[i:i + batch_size]), device)).argmax(-1).cpu()
                          for i in range(0, len(index), batch_size)])

    @staticmethod
    def _on(batch: dict[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
        return {key: value.to(device) for key, value in batch.items()}

    def agreement(self, q_net) -> tuple[float, float]:
        """``(with the init, with the expert's labels)``: the share of ``AGREEMENT_STATES`` evenly spaced
        states on which ``q_net``'s greedy meta-action is the init's, and the expert's."""
        index = torch.linspace(0, len(self) - 1, min(len(self), AGREEMENT_STATES)).round().long()
        actions = self.greedy(q_net, index)
        return (float((actions == self.init_actions[index]).float().mean()),
                float((actions == self.labels[index]).float().mean()))


def _data_files(specs) -> list[Path]:
    from agents.training.dagger_data import data_files

    return [file for spec in specs for file in data_files(spec)]


def _read(files: list[dict]) -> tuple[dict[str, np.ndarray], np.ndarray, list[int]]:
    """The concatenated observations and labels of the data files ``files`` (``path`` each), and
    each file's number of states."""
    from agents.training.dagger_data import OBSERVATION_KEYS, labelled_states

    parts = []
    for entry in files:
        arrays = labelled_states(Path(entry["path"]))
        if arrays is None:
            raise ValueError(f"demonstration file {entry['path']} is not a whole DAgger data file")
        parts.append(arrays)
    observations = {key: np.concatenate([p[key] for p in parts]) for key in OBSERVATION_KEYS}
    return observations, np.concatenate([p["label"] for p in parts]), [len(p["label"]) for p in parts]


def prepare_demonstrations(specs: tuple[str, ...] | None, init_q_net: Callable[[], torch.nn.Module], out: Path,
                           resume: bool) -> Demonstrations:
    """The demonstrations of a run in ``out``: on a new run, the DAgger data sets ``specs``
    (``RUN_DIR`` or ``RUN_DIR:A-B``) with the greedy actions of the init's q-net (``init_q_net()``), recorded in
    ``out/demonstrations/``; on a resumed run with a record, the recorded files and actions
    (``ValueError`` if a file changed or ``specs`` are not the recorded ones; None: the record's)."""
    record = Path(out) / RECORD
    if resume and (record / "files.json").exists():
        saved = json.loads((record / "files.json").read_text())
        if specs is not None and list(saved["specs"]) != list(specs):
            raise ValueError(f"TrainConfig.demo_data of a resumed run must be its own ({' '.join(saved['specs'])}, "
                             f"{record / 'files.json'}), got {' '.join(specs) or 'none'}")
        for entry in saved["files"]:
            if Path(entry["path"]).exists() and _digest(Path(entry["path"])) != entry["sha256"]:
                raise ValueError(f"demonstration file {entry['path']} changed since the run started (SHA-256 "
                                 f"{entry['sha256'][:12]}... recorded in {record / 'files.json'}): resume with it restored")
        observations, labels, counts = _read(saved["files"])
        if counts != [entry["states"] for entry in saved["files"]]:
            raise ValueError(f"the demonstration files hold {counts} states, {record / 'files.json'} recorded "
                             f"{[entry['states'] for entry in saved['files']]}")
        init_actions = np.load(record / "init_actions.npy")
        files = saved["files"]
    else:
        files = [{"path": str(path.resolve()), "sha256": _digest(path)} for path in _data_files(specs)]
        observations, labels, counts = _read(files)
        for entry, count in zip(files, counts):
            entry["states"] = count
        init_actions = None
    demos = Demonstrations({k: torch.as_tensor(v) for k, v in observations.items()}, torch.as_tensor(labels).long(),
                           torch.zeros(len(labels), dtype=torch.long), files)
    if init_actions is None:
        init_actions = demos.greedy(init_q_net(), torch.arange(len(demos))).numpy()
        record.mkdir(parents=True, exist_ok=True)
        write_atomically(record / "init_actions.npy", lambda f: np.save(f, init_actions))
        write_json_atomically(record / "files.json", {"specs": list(specs), "files": files})
    if len(init_actions) != len(demos):
        raise ValueError(f"{record / 'init_actions.npy'} holds {len(init_actions)} actions for {len(demos)} "
                         "demonstration states: the record is not this run's")
    demos.init_actions = torch.as_tensor(init_actions).long()
    return demos


def attach(config, model, out: Path, resumed: bool) -> Demonstrations | None:
    """``config.demo_data``'s demonstrations for a run of ``config`` (a ``TrainConfig``) in ``out``
    (None without), and with ``config.keep_prior`` the ``PriorKeeper`` of ``model`` (a
    ``KeepPriorDQN``) on them; its batches seeded by the seed and the step it resumes at."""
    if not config.demo_data:
        return None
    from agents.training.runs import initial_prior

    # a new run's model holds the init's weights still; a resumed one's record has the init's actions
    init = (lambda: initial_prior(config).policy.q_net) if resumed else (lambda: model.policy.q_net)
    demos = prepare_demonstrations(config.demo_data, init, out, resumed)
    if config.keep_prior:
        seed = int(np.random.SeedSequence([config.seed, model.num_timesteps]).generate_state(1)[0])
        model.keeper = PriorKeeper(demos, config.keep_prior, config.keep_prior_weight, config.keep_prior_margin,
                                   config.keep_prior_decay_steps, config.keep_prior_batch_size,
                                   torch.Generator().manual_seed(seed))
    return demos


def large_margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's ``J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)`` per state, ``l = margin`` for ``a != a_E``:
    0 once the expert's action leads every other by ``margin``, else the shortfall.

    :param q: ``(B, A)`` Q-values; ``expert``: ``(B,)`` the expert's actions. :return: ``(B,)``."""
    expert = expert.long()[:, None]
    margins = torch.full_like(q, margin).scatter(1, expert, 0.0)  # l(a_E, a)
    return (q + margins).max(dim=1).values - q.gather(1, expert).squeeze(1)


class PriorKeeper:
    """The ``--keep-prior`` loss term and its schedule (module docstring).

    :param mode: ``"margin"`` or ``"bc"``; ``weight``: lambda at step 0 (> 0); ``margin``: DQfD's ``l``
        [Q units]; ``decay_steps``: [env steps] of the linear decay to 0 (0: constant);
        ``batch_size``: demonstration states per gradient step; ``generator``: the batches' order."""

    def __init__(self, demos: Demonstrations, mode: str, weight: float, margin: float, decay_steps: int,
                 batch_size: int, generator: torch.Generator):
        if mode not in KEEP_PRIOR_MODES:
            raise ValueError(f"PriorKeeper mode must be one of {', '.join(KEEP_PRIOR_MODES)}, got {mode!r}")
        self.demos, self.mode, self.weight, self.margin = demos, mode, weight, margin
        self.decay_steps, self.batch_size, self.generator = decay_steps, batch_size, generator

    def weight_at(self, steps: int) -> float:
        """lambda at env step ``steps`` of the run."""
        if not self.decay_steps:
            return self.weight
        return self.weight * max(0.0, 1.0 - steps / self.decay_steps)

    def loss(self, q_net) -> torch.Tensor:
        """``J`` on a fresh batch of demonstration states (a scalar with its graph)."""
        index = torch.randint(len(self.demos), (self.batch_size,), generator=self.generator)
        device = next(q_net.parameters()).device
        q = q_net(Demonstrations._on(self.demos.batch(index), device))  # (B, A)
        if self.mode == "bc":
            return F.cross_entropy(q, self.demos.init_actions[index].to(device))
        return large_margin_loss(q, self.demos.labels[index].to(device), self.margin).mean()


class KeepPriorDQN(DQN):
    """SB3's DQN whose every gradient step adds ``keeper``'s term to the TD loss (``keeper`` None:
    SB3's DQN update). Saved and loaded as a plain DQN zip (``DQN.load`` reads it); ``keeper`` is
    not saved: the run's demonstration record gives it back on ``--resume``."""

    def __init__(self, *args, keeper: PriorKeeper | None = None, **kwargs):
        self.keeper = keeper
        super().__init__(*args, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "keeper"]

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """SB3's ``DQN.train`` (1-step TD target from the target network, Huber loss, gradient norm
        clipped) with ``keeper.weight_at(num_timesteps) * keeper.loss`` added."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        weight = self.keeper.weight_at(self.num_timesteps) if self.keeper is not None else 0.0
        td_losses, keep_losses = [], []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = data.discounts if getattr(data, "discounts", None) is not None else self.gamma
            with torch.no_grad():
                next_q = self.q_net_target(data.next_observations).max(dim=1).values.reshape(-1, 1)
                target = data.rewards + (1 - data.dones) * discounts * next_q
            current = torch.gather(self.q_net(data.observations), dim=1, index=data.actions.long())
            td = F.smooth_l1_loss(current, target)
            loss = td
            if weight > 0:
                keep = self.keeper.loss(self.q_net)
                loss = td + weight * keep
                keep_losses.append(keep.item())
            td_losses.append(td.item())
            self.policy.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(td_losses))
        if keep_losses:
            self.logger.record("train/keep_prior_loss", np.mean(keep_losses))
        self.logger.record("train/keep_prior_weight", weight)
