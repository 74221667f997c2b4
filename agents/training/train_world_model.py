"""Train the world model's image residual: ``python -m agents.training.train_world_model --help``.

Data: fresh roll-outs on ``holo/MultiScenario-v0`` of a high-level policy through ``g``: the
trained prior (``--prior models/prior_dqn.zip``) or, without one, the scripted goal search
(``agents.training.scripted``) with ``--epsilon`` random meta-actions for coverage. Each transition keeps
the executed low-level action, the observation and the ego's whole-pixel shift. (The paper draws
from the RL replay buffer; fresh roll-outs need no 2.6 GB buffer on disk.)

Trained as it is used: in a 4-step roll-out from a start frame, every input but the first
observation is what the planner would give the net (``planner_inputs``): the ego moved by the
bicycle model under the executed controls, the neighbours at constant velocity, the kinematics,
goal and whole-pixel shift recomputed from those predicted states (``HybridWorldModel.advance``
does the same at planning time). Only the target images are the env's.

Loss: the paper's weighted pixelwise L1 (``agents.networks.world_model.weighted_l1``) normalised once
over all steps and pixels of the roll-outs (``sum_{t,p} w |.| / sum_{t,p} w``), teacher forcing
decayed linearly from 1.0 to 0.25 (the probability that a step's input image is the true one
rather than the model's own prediction), Adam 3e-4. Batch 64 instead of the paper's 512 (one CPU
thread). Checkpoints, progress bar, ``--resume``: a checkpoint holds the net, Adam's state, the
update count and the batch sampling's generator, so a run killed and resumed to the same
``--updates`` gives the weights an uninterrupted one does (a checkpoint from before the generator was
saved resumes with the generator seeded ``seed + updates``).
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from agents.training.state_files import NPZ_ERRORS, first_line
from agents.networks.world_model import ImageResidualNet, pixel_shift, predicted_step, weighted_l1
from holo_env.config import EnvConfig
from holo_env.observation import goal_observation, kinematics_observation


@dataclass
class WorldModelTrainConfig:
    """Defaults: the paper's, except where a comment says why not."""

    out_dir: str = "runs/world_model"  # the collected data, checkpoints and world_model.pt
    prior: str = ""  # path of a trained prior (SB3 DQN); empty: scripted goal search
    epsilon: float = 0.3  # share of random meta-actions in the data roll-outs
    episodes: int = 200  # data roll-outs
    seed: int = 0  # random seed of the data roll-outs (episode i is seeded seed + i), the initial weights and the batch sampling
    rollout: int = 4  # steps per training roll-out (paper); at most the longest episode's control steps
    batch_size: int = 64  # roll-outs per update (paper 512: one CPU thread)
    learning_rate: float = 3e-4  # Adam's step size (paper)
    updates: int = 20_000  # gradient updates in all (a resumed run continues to this count)
    teacher_forcing_start: float = 1.0  # probability of a true input image at the first update (paper)
    teacher_forcing_end: float = 0.25  # probability at the last update, linear in between (paper)
    checkpoint_every: int = 1000  # [updates] between checkpoints (for --resume)

    def __post_init__(self):
        """Every number checked (finite, in range) before a run starts: ``ValueError`` naming the field."""
        from holo_env.validation import check_int, check_real

        for name in ("episodes", "rollout", "batch_size", "updates", "checkpoint_every"):
            check_int("WorldModelTrainConfig", name, getattr(self, name), 1, 10**9)
        check_int("WorldModelTrainConfig", "seed", self.seed, 0, 2**32 - 1 - self.episodes)  # episode i: seed + i
        for name in ("epsilon", "teacher_forcing_start", "teacher_forcing_end"):
            check_real("WorldModelTrainConfig", name, getattr(self, name), 0.0, 1.0)
        check_real("WorldModelTrainConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)
        longest, why = longest_episode()
        if self.rollout > longest:  # no episode of the data could hold one roll-out
            raise ValueError(f"WorldModelTrainConfig.rollout must be at most {longest}, the control steps of the "
                             f"longest episode ({why}), got {self.rollout}")


def longest_episode(config: EnvConfig = EnvConfig()) -> tuple[int, str]:
    """The control steps of the longest episode ``collect``'s env can drive (its time limit), and
    which it is (``"roundabout: 35 s at 5 Hz"``)."""
    steps, name = max((int(round(config.time_limit[name] * config.policy_frequency)), name)
                      for name in config.scenarios)
    return steps, f"{name}: {config.time_limit[name]:g} s at {config.policy_frequency:g} Hz"


def collect(config: WorldModelTrainConfig, env_id: str = "holo/MultiScenario-v0",
            env_kwargs: dict | None = None) -> dict[str, np.ndarray]:
    """Roll out the data policy; per step: obs, executed action, pixel shift, episode id
    (``env_kwargs``: the env's options, e.g. ``{"traffic_profile": "paper"}``)."""
    from agents.training.scripted import GoalSearchPolicy

    env = gym.make(env_id, action_type="high", **(env_kwargs or {}))
    rng = np.random.default_rng(config.seed)
    if config.prior:
        from agents.model_files import load_sb3_model

        model = load_sb3_model("prior", config.prior)  # a DQN with finite weights, or a ModelError naming the file
        choose = lambda obs: int(model.predict(obs, deterministic=True)[0])  # noqa: E731
    else:
        oracle = GoalSearchPolicy(env, depth=2)
        choose = lambda obs: oracle()  # noqa: E731
    u = env.unwrapped
    data = {k: [] for k in ("kinematics", "image", "goal", "action", "shift", "episode", "ego", "goal_world")}
    neighbours = []  # (M_t, 4) per frame, padded to one array at the end
    for episode in tqdm(range(config.episodes), desc="collecting", leave=False):
        obs, _ = env.reset(seed=config.seed + episode)
        done = False
        while not done:
            h = int(rng.integers(5)) if rng.uniform() < config.epsilon else choose(obs)
            before = u.ego.position.copy()
            for key in ("kinematics", "image", "goal"):
                data[key].append(obs[key])
            data["ego"].append(u.ego_state())
            data["goal_world"].append(u.goal.copy())
            neighbours.append(u.neighbour_states()[0])
            obs, _, terminated, truncated, info = env.step(h)
            data["action"].append(info["action"])
            data["shift"].append(pixel_shift(before, u.ego.position, u.config.image_scale))
            data["episode"].append(episode)
            done = terminated or truncated
        for key in ("kinematics", "image", "goal"):  # the final observation closes the sequence
            data[key].append(obs[key])
        data["ego"].append(u.ego_state())
        data["goal_world"].append(u.goal.copy())
        neighbours.append(u.neighbour_states()[0])
        data["action"].append(np.zeros(2))
        data["shift"].append(np.zeros(2, dtype=np.int64))
        data["episode"].append(-1 - episode)  # marks an episode's last frame: no transition from it
    env.close()
    out = {k: np.asarray(v) for k, v in data.items()}
    padded = np.full((len(neighbours), max(len(n) for n in neighbours), 4), np.nan)  # NaN rows: absent
    for i, n in enumerate(neighbours):
        padded[i, :len(n)] = n
    out["neighbours"] = padded
    return out


def planner_inputs(data: dict[str, np.ndarray], starts: np.ndarray, rollout: int,
                   config: EnvConfig = EnvConfig()) -> dict[str, np.ndarray]:
    """What ``HybridWorldModel`` feeds the net at each step of a roll-out from each start.

    Step 0 has the env's observation; each later step the states ``predicted_step`` gives under
    the recorded controls (the same prediction as the planner's), observed by
    ``holo_env.observation``; the shift of every step is the predicted ego's whole-pixel move.

    :param data: ``collect``'s arrays: ``ego`` ``(N, 4)``, ``neighbours`` ``(N, M, 4)`` (NaN: absent),
        ``goal_world`` ``(N, 2)``, ``action`` ``(N, 2)``, ``kinematics`` ``(N, V, 7)``, ``goal`` ``(N, 2)``.
    :param starts: ``(S,)`` frame indices with ``rollout`` steps ahead in their episode.
    :return: ``kinematics`` ``(S, R, V, 7)`` float32, ``goal`` ``(S, R, 2)`` float32, ``shift``
        ``(S, R, 2)`` int64 (R = ``rollout``).
    """
    starts = np.asarray(starts)
    n, v = len(starts), data["kinematics"].shape[1]
    kinematics = np.empty((n, rollout, v, data["kinematics"].shape[2]), np.float32)
    goal = np.empty((n, rollout, 2), np.float32)
    shift = np.empty((n, rollout, 2), np.int64)
    ego = data["ego"][starts].astype(float)
    neighbours = data["neighbours"][starts].astype(float)
    present = ~np.isnan(neighbours[..., 0])
    goal_world = data["goal_world"][starts]
    kinematics[:, 0], goal[:, 0] = data["kinematics"][starts], data["goal"][starts]
    for k in range(rollout):
        if k > 0:
            for j in range(n):
                kinematics[j, k] = kinematics_observation(ego[j], neighbours[j][present[j]], config)
                goal[j, k] = goal_observation(ego[j], goal_world[j], config)
        ego, neighbours, shift[:, k] = predicted_step(ego, neighbours, data["action"][starts + k], config)
    return {"kinematics": kinematics, "goal": goal, "shift": shift}


def start_indices(episode: np.ndarray, rollout: int) -> np.ndarray:
    """Indices i such that i..i+rollout are one episode's consecutive frames (none if no episode is that long)."""
    ok = np.ones(max(0, len(episode) - rollout), dtype=bool)
    for k in range(rollout):
        ok &= (episode[k:len(episode) - rollout + k] >= 0)
        ok &= episode[k:len(episode) - rollout + k] == episode[:len(episode) - rollout]
    return np.nonzero(ok)[0]


def rollout_loss(net: ImageResidualNet, data: dict[str, torch.Tensor], inputs: dict[str, torch.Tensor],
                 starts: torch.Tensor, rows: torch.Tensor, rollout: int, teacher_forcing: float,
                 generator: torch.Generator) -> torch.Tensor:
    """The weighted L1 of a ``rollout``-step prediction from each start, over all steps at once.

    :param data: ``image`` ``(N, 1, n, n)`` uint8 and ``action`` ``(N, 2)``; ``inputs``: ``planner_inputs``
        as tensors; ``starts``: ``(B,)`` frame indices; ``rows``: ``(B,)`` their rows in ``inputs``.
    """
    image = data["image"][starts].float() / 255.0
    predictions, targets = [], []
    for k in range(rollout):
        i = starts + k
        predicted = net.predict_image(inputs["kinematics"][rows, k], image, inputs["goal"][rows, k],
                                      data["action"][i], inputs["shift"][rows, k])
        target = data["image"][i + 1].float() / 255.0
        predictions.append(predicted)
        targets.append(target)
        keep_true = torch.rand(len(starts), generator=generator) < teacher_forcing
        image = torch.where(keep_true[:, None, None, None], target, predicted)
    # sum_{t,p} w |.| / sum_{t,p} w: one normalisation over the roll-out, as the paper writes it
    return weighted_l1(torch.stack(predictions, 1), torch.stack(targets, 1))


def initial_network(seed: int) -> ImageResidualNet:
    """The image residual's starting weights, drawn from ``seed`` (two runs of one config start alike);
    torch's global random state is left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ImageResidualNet()


def train(config: WorldModelTrainConfig, resume: bool = False) -> ImageResidualNet:
    """Collect (or, resumed, reuse) the data and train to ``config.updates``; one run at a time per
    ``out_dir`` (``claim_folder``). ``NonFiniteTraining`` if a loss or weight becomes NaN: the last
    checkpoint is kept, no ``world_model.pt`` written."""
    from agents.model_files import load_sb3_model
    from agents.training.state_files import claim_folder

    if config.prior and not (resume and (Path(config.out_dir) / "data.npz").exists()):
        load_sb3_model("prior", config.prior)  # a bad --prior fails now, before the folder is made
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with claim_folder(out, "--out-dir"):
        return _train(config, resume, out)


def _train(config: WorldModelTrainConfig, resume: bool, out: Path) -> ImageResidualNet:
    from agents.training.runs import NonFiniteTraining, append_session
    from agents.training.state_files import remove_stale_temporaries, write_atomically, write_json_atomically

    torch.set_num_threads(1)
    start = time.time()  # the session's wall time counts the data collection too
    remove_stale_temporaries(out)
    data_path = out / "data.npz"
    if resume and data_path.exists():
        raw = read_data(data_path)
    else:
        raw = collect(config)
        write_atomically(data_path, lambda f: np.savez_compressed(f, **raw))
    # recorded before the checks below: a run refused once its data is known resumes with its options
    write_json_atomically(out / "config.json", {**asdict(config), "command": command_line(config)})
    starts_np = start_indices(raw["episode"], config.rollout)
    check_batches(config, raw, starts_np, data_path)
    data = {"image": torch.as_tensor(raw["image"]), "action": torch.as_tensor(raw["action"]).float()}
    inputs = {k: torch.as_tensor(v) for k, v in planner_inputs(raw, starts_np, config.rollout).items()}
    starts_all = torch.as_tensor(starts_np)
    net = initial_network(config.seed)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    generator = torch.Generator().manual_seed(config.seed)
    done = 0
    checkpoint = out / "checkpoint.pt"
    if resume and checkpoint.exists():
        done = load_checkpoint(checkpoint, net, optimiser, generator, config)
    bar = tqdm(range(done, config.updates), desc="training", initial=done, total=config.updates)
    for update in bar:
        progress = update / max(1, config.updates - 1)
        teacher_forcing = config.teacher_forcing_start + progress * (config.teacher_forcing_end - config.teacher_forcing_start)
        rows = torch.randint(len(starts_all), (config.batch_size,), generator=generator)
        loss = rollout_loss(net, data, inputs, starts_all[rows], rows, config.rollout, teacher_forcing, generator)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if not (torch.isfinite(loss) and all(bool(torch.isfinite(p).all()) for p in net.parameters())):
            kept = f"{checkpoint} ({done} updates) is kept" if done or checkpoint.exists() else "no checkpoint yet"
            raise NonFiniteTraining(f"world-model training stopped at update {update + 1}: its loss ({loss.item()}) "
                                    f"or weights are not finite; {kept}. Lower --learning-rate")
        bar.set_postfix(loss=f"{loss.item():.4f}", tf=f"{teacher_forcing:.2f}")
        if (update + 1) % config.checkpoint_every == 0 or update + 1 == config.updates:
            state = {"net": net.state_dict(), "optimiser": optimiser.state_dict(), "updates": update + 1,
                     "generator": generator.get_state()}
            write_atomically(checkpoint, lambda f: torch.save(state, f))
            done = update + 1
    write_atomically(out / "world_model.pt", lambda f: torch.save(net.state_dict(), f))
    append_session(out, config.updates, time.time() - start)
    return net


def read_data(path: Path) -> dict[str, np.ndarray]:
    """The collected data a resumed run reuses; ``SystemExit`` naming the file if it is not a whole one
    of this version (``collect``'s arrays)."""
    try:
        with np.load(path) as data:
            raw = {k: data[k] for k in data.files}
    except NPZ_ERRORS as error:
        raise SystemExit(f"error: cannot resume: {path} is not a whole data file ({first_line(error)}): "
                         "delete it to collect the data again (the same --seed drives the same episodes)") from None
    if "ego" not in raw or "episode" not in raw:
        raise SystemExit(f"error: {path} has no ego / neighbour states (collected before the world model was trained "
                         "on planner inputs): delete it to collect again")
    return raw


def check_batches(config: WorldModelTrainConfig, raw: dict[str, np.ndarray], starts: np.ndarray,
                  data_path: Path) -> None:
    """``SystemExit`` naming the option unless the data holds a roll-out of ``--rollout`` steps and at
    least ``--batch-size`` of them: batches are drawn with replacement, so a larger one would repeat
    roll-outs (and a huge one exhaust memory) instead of failing. The data is kept for a ``--resume``."""
    if not len(starts):
        longest = int(np.bincount(raw["episode"][raw["episode"] >= 0]).max(initial=0))
        raise SystemExit(f"error: --rollout {config.rollout}: no episode of the data ({data_path}) has that many "
                         f"steps (the longest has {longest}): give --resume --rollout {longest} or less to use it, "
                         "or collect more --episodes with --overwrite")
    if config.batch_size > len(starts):
        raise SystemExit(f"error: --batch-size {config.batch_size} is more than the {len(starts)} roll-outs of "
                         f"{config.rollout} steps in the data ({data_path}): give --resume --batch-size "
                         f"{len(starts)} or less to use it, or collect more --episodes with --overwrite")


def load_checkpoint(path: Path, net: ImageResidualNet, optimiser: torch.optim.Optimizer,
                    generator: torch.Generator, config: WorldModelTrainConfig) -> int:
    """The state of ``path`` loaded into ``net``, ``optimiser`` and ``generator``; the updates it had
    done. ``SystemExit`` naming the file if it is not a whole checkpoint of this net."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        net.load_state_dict(state["net"])
        optimiser.load_state_dict(state["optimiser"])
        done = int(state["updates"])
    except (RuntimeError, OSError, EOFError, ValueError, KeyError, TypeError, pickle.UnpicklingError) as error:
        raise SystemExit(f"error: cannot resume: {path} is not a whole checkpoint ({first_line(error)}): "
                         "delete it to train from update 0 on the collected data, or start afresh with "
                         "--overwrite") from None
    for group in optimiser.param_groups:  # a --learning-rate given with --resume is the one used
        group["lr"] = config.learning_rate
    if "generator" in state:
        generator.set_state(state["generator"])
    else:  # saved before the generator was: a sampling stream of its own (not an uninterrupted run's)
        generator.manual_seed(config.seed + done)
    return done


def command_line(config: WorldModelTrainConfig) -> str:
    """The CLI call that gives ``config`` (options that differ from the defaults)."""
    from agents.cli import command_line as cli

    return cli("agents.training.train_world_model", asdict(config), WorldModelTrainConfig())


def make_parser() -> argparse.ArgumentParser:
    from agents.training.resume import resumable_parser

    return resumable_parser(WorldModelTrainConfig(), "reuse the collected data and the last checkpoint",
                            __doc__.splitlines()[0])


def main(argv=None) -> None:
    from agents.model_files import model_errors_exit
    from agents.training.resume import parse_run
    from agents.training.runs import run_errors_exit

    config, resume, _ = parse_run(make_parser(), WorldModelTrainConfig, "world_model", argv)
    with model_errors_exit(), run_errors_exit():  # a bad --prior: one line naming it, not a traceback
        train(config, resume=resume)


if __name__ == "__main__":
    main()
