import gymnasium as gym
import numpy as np

from benchmarks.evaluate import Job, run_job
from benchmarks.figures import plot_success, plot_trajectories, record_animation, telling_episode


class Idle:  # a stand-in prior: always IDLE
    action_space = gym.spaces.Discrete(5)

    def predict(self, obs, deterministic=True):
        return np.array(1), None


def test_trajectory_and_success_figures_from_recorded_episodes(tmp_path):
    records = [run_job(Job(m, "intersection", e, 40 + e, "linear:1" if m == "MPPI" else "-"), {"prior": Idle()})
               for m in ("MPPI", "Prior") for e in (0, 1)]
    episode = telling_episode(records)
    assert episode in (0, 1)
    plot_trajectories(records, episode, tmp_path / "trajectories.png")
    plot_success(records, tmp_path / "success.png", "linear:1")
    assert (tmp_path / "trajectories.png").stat().st_size > 0 and (tmp_path / "success.png").stat().st_size > 0


def test_animation_draws_the_plans_of_a_holo_mppi_episode(tmp_path):
    from PIL import Image

    class Faster(Idle):
        def predict(self, obs, deterministic=True):
            return np.array(3), None

    info = record_animation("straight", 3, {"prior": Faster()}, tmp_path / "a.gif", size=120, max_steps=3)
    assert info["frames"] == 3
    gif = Image.open(tmp_path / "a.gif")
    assert gif.size == (120, 120) and gif.n_frames == 3
