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
    plot_trajectories(records, episode, tmp_path / "trajectories.png")
    plot_success(records, tmp_path / "success.png", "linear:1")
    assert (tmp_path / "trajectories.png").stat().st_size > 0 and (tmp_path / "success.png").stat().st_size > 0


def test_the_telling_episode_is_one_holo_mppi_solves_and_the_others_fail():
    def record(method, episode, success):
        return {"method": method, "scenario": "intersection", "episode": episode, "success": success,
                "cost": "linear:1", "path": [[0.0, 0.0]], "model": "p.zip" if method == "HOLO-MPPI" else "",
                "sampler_seed": 0}
    outcomes = {0: (True, True, True), 1: (True, True, False), 2: (True, False, False), 3: (False, False, False)}
    records = [record(m, e, ok) for e, oks in outcomes.items() for m, ok in zip(("HOLO-MPPI", "MPPI", "Prior"), oks)]
    assert telling_episode(records) == 2
    assert telling_episode([r for r in records if r["episode"] in (0, 3)]) == 0  # none telling: the first


def test_animation_draws_the_plans_of_a_holo_mppi_episode(tmp_path):
    from PIL import Image

    class Faster(Idle):
        def predict(self, obs, deterministic=True):
            return np.array(3), None

    info = record_animation("straight", 3, {"prior": Faster()}, tmp_path / "a.gif", size=120, max_steps=3)
    assert info["frames"] == 3
    gif = Image.open(tmp_path / "a.gif")
    assert gif.size == (120, 120) and gif.n_frames == 3
