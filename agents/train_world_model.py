"""Train the world model's image residual: ``python -m agents.train_world_model --help``.

Data: fresh roll-outs on ``holo/MultiScenario-v0`` of a high-level policy through ``g``: the
trained prior (``--prior models/prior_dqn.zip``) or, without one, the scripted goal search
(``agents.scripted``) with ``--epsilon`` random meta-actions for coverage. Each transition keeps
the executed low-level action, the observation and the ego's whole-pixel shift. (The paper draws
from the RL replay buffer; fresh roll-outs need no 2.6 GB buffer on disk.)

Loss: the paper's weighted pixelwise L1 (``agents.world_model.weighted_l1``) over 4-step
roll-outs from each sampled start, teacher forcing decayed linearly from 1.0 to 0.25 (the
probability that a step's input image is the true one rather than the model's own prediction),
Adam 3e-4. Batch 64 instead of the paper's 512 (one CPU thread). Checkpoints, progress bar,
``--resume``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from agents.world_model import ImageResidualNet, pixel_shift, weighted_l1


@dataclass
class WorldModelTrainConfig:
    """Defaults: the paper's, except where a comment says why not."""

    out_dir: str = "runs/world_model"
    prior: str = ""  # path of a trained prior (SB3 DQN); empty: scripted goal search
    epsilon: float = 0.3  # share of random meta-actions in the data roll-outs
    episodes: int = 200  # data roll-outs
    seed: int = 0
    rollout: int = 4  # steps per training roll-out (paper)
    batch_size: int = 64  # paper 512: one CPU thread
    learning_rate: float = 3e-4  # paper
    updates: int = 20_000
    teacher_forcing_start: float = 1.0  # paper
    teacher_forcing_end: float = 0.25  # paper
    checkpoint_every: int = 1000


def collect(config: WorldModelTrainConfig, env_id: str = "holo/MultiScenario-v0") -> dict[str, np.ndarray]:
    """Roll out the data policy; per step: obs, executed action, pixel shift, episode id."""
    from agents.scripted import GoalSearchPolicy

    env = gym.make(env_id, action_type="high")
    rng = np.random.default_rng(config.seed)
    if config.prior:
        from stable_baselines3 import DQN

        model = DQN.load(config.prior, device="cpu")
        choose = lambda obs: int(model.predict(obs, deterministic=True)[0])  # noqa: E731
    else:
        oracle = GoalSearchPolicy(env, depth=2)
        choose = lambda obs: oracle()  # noqa: E731
    data = {k: [] for k in ("kinematics", "image", "goal", "action", "shift", "episode")}
    for episode in tqdm(range(config.episodes), desc="collecting", leave=False):
        obs, _ = env.reset(seed=config.seed + episode)
        done = False
        while not done:
            h = int(rng.integers(5)) if rng.uniform() < config.epsilon else choose(obs)
            before = env.unwrapped.ego.position.copy()
            next_obs, _, terminated, truncated, info = env.step(h)
            for key in ("kinematics", "image", "goal"):
                data[key].append(obs[key])
            data["action"].append(info["action"])
            data["shift"].append(pixel_shift(before, env.unwrapped.ego.position, env.unwrapped.config.image_scale))
            data["episode"].append(episode)
            obs, done = next_obs, terminated or truncated
        for key in ("kinematics", "image", "goal"):  # the final observation closes the sequence
            data[key].append(obs[key])
        data["action"].append(np.zeros(2))
        data["shift"].append(np.zeros(2, dtype=np.int64))
        data["episode"].append(-1 - episode)  # marks an episode's last frame: no transition from it
    env.close()
    return {k: np.asarray(v) for k, v in data.items()}


def start_indices(episode: np.ndarray, rollout: int) -> np.ndarray:
    """Indices i such that i..i+rollout are one episode's consecutive frames."""
    ok = np.ones(len(episode) - rollout, dtype=bool)
    for k in range(rollout):
        ok &= (episode[k:len(episode) - rollout + k] >= 0)
        ok &= episode[k:len(episode) - rollout + k] == episode[:len(episode) - rollout]
    return np.nonzero(ok)[0]


def rollout_loss(net: ImageResidualNet, data: dict[str, torch.Tensor], starts: torch.Tensor, rollout: int,
                 teacher_forcing: float, generator: torch.Generator) -> torch.Tensor:
    """Mean weighted L1 over a ``rollout``-step prediction from each start."""
    image = data["image"][starts].float() / 255.0
    losses = []
    for k in range(rollout):
        i = starts + k
        predicted = net.predict_image(data["kinematics"][i], image, data["goal"][i], data["action"][i], data["shift"][i])
        target = data["image"][i + 1].float() / 255.0
        losses.append(weighted_l1(predicted, target))
        keep_true = torch.rand(len(starts), generator=generator) < teacher_forcing
        image = torch.where(keep_true[:, None, None, None], target, predicted)
    return torch.stack(losses).mean()


def train(config: WorldModelTrainConfig, resume: bool = False) -> ImageResidualNet:
    torch.set_num_threads(1)
    start = time.time()  # the session's wall time counts the data collection too
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data_path = out / "data.npz"
    if resume and data_path.exists():
        raw = dict(np.load(data_path))
    else:
        raw = collect(config)
        np.savez_compressed(data_path, **raw)
    data = {k: torch.as_tensor(v) for k, v in raw.items()}
    for key in ("kinematics", "goal", "action"):
        data[key] = data[key].float()
    starts_all = torch.as_tensor(start_indices(raw["episode"], config.rollout))
    net = ImageResidualNet()
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    done = 0
    checkpoint = out / "checkpoint.pt"
    if resume and checkpoint.exists():
        state = torch.load(checkpoint)
        net.load_state_dict(state["net"])
        optimiser.load_state_dict(state["optimiser"])
        done = state["updates"]
    generator = torch.Generator().manual_seed(config.seed + done)
    (out / "config.json").write_text(json.dumps({**asdict(config), "command": command_line(config)}, indent=2))
    bar = tqdm(range(done, config.updates), desc="training", initial=done, total=config.updates)
    for update in bar:
        progress = update / max(1, config.updates - 1)
        teacher_forcing = config.teacher_forcing_start + progress * (config.teacher_forcing_end - config.teacher_forcing_start)
        starts = starts_all[torch.randint(len(starts_all), (config.batch_size,), generator=generator)]
        loss = rollout_loss(net, data, starts, config.rollout, teacher_forcing, generator)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", tf=f"{teacher_forcing:.2f}")
        if (update + 1) % config.checkpoint_every == 0 or update + 1 == config.updates:
            torch.save({"net": net.state_dict(), "optimiser": optimiser.state_dict(), "updates": update + 1}, checkpoint)
    torch.save(net.state_dict(), out / "world_model.pt")
    with (out / "sessions.csv").open("a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')},{config.updates},{time.time() - start:.1f}\n")
    return net


def command_line(config: WorldModelTrainConfig) -> str:
    """The CLI call that gives ``config`` (options that differ from the defaults)."""
    from agents.training import command_line as cli

    return cli("agents.train_world_model", asdict(config), WorldModelTrainConfig())


def main(argv=None) -> None:
    from agents.training import add_config_options

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_options(parser, WorldModelTrainConfig())
    parser.add_argument("--resume", action="store_true", help="reuse the collected data and the last checkpoint")
    args = vars(parser.parse_args(argv))
    resume = args.pop("resume")
    train(WorldModelTrainConfig(**args), resume=resume)


if __name__ == "__main__":
    main()
