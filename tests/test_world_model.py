import json

import gymnasium as gym

import numpy as np
import pytest
import torch

from agents.networks.policy import HoloFeaturesExtractor
from agents.networks.world_model import HybridWorldModel, ImageResidualNet, pixel_shift, shift_image, weighted_l1
from holo_env.bev import ego_pixel

from conftest import clear_traffic


def test_shift_image_moves_by_whole_pixels():
    image = torch.arange(2 * 1 * 5 * 5, dtype=torch.float32).view(2, 1, 5, 5)
    out = shift_image(image, torch.tensor([[1, 0], [-2, 1]]))
    torch.testing.assert_close(out[0, 0, :, :4], image[0, 0, :, 1:])  # moved right: columns shift left
    assert torch.all(out[0, 0, :, 4] == 0)
    torch.testing.assert_close(out[1, 0, :4, 2:], image[1, 0, 1:, :3])
    assert torch.all(out[1, 0, 4] == 0) and torch.all(out[1, 0, :, :2] == 0)
    torch.testing.assert_close(shift_image(image, torch.zeros(2, 2, dtype=torch.long)), image)
    for shift in ([1, 0], [-2, 1], [3, -4], [7, 0], [0, -9]):  # batch 1 takes a faster path: same result
        batch = torch.tensor([shift, shift])
        torch.testing.assert_close(shift_image(image[:1], batch[:1]), shift_image(image, batch)[:1])


@pytest.mark.parametrize("env_id", ["holo/Roundabout-v0", "holo/Merge-v0"])
def test_T_alone_reproduces_a_pure_translation_frame(make_env, env_id):
    """On an empty road the next frame's road layer is exactly T(current frame)."""
    env = make_env(env_id)
    env.reset(seed=3)
    clear_traffic(env)
    u = env.unwrapped
    before = u.ego.position.copy()
    road_before = u._bev.static_view(ego_pixel(before, 1.0))
    for _ in range(3):
        env.step(np.array([1.0, 0.05], dtype=np.float32))
    after = u.ego.position.copy()
    road_after = u._bev.static_view(ego_pixel(after, 1.0))
    shift = torch.as_tensor(pixel_shift(before, after, 1.0))[None]
    predicted = shift_image(torch.as_tensor(road_before, dtype=torch.float32)[None, None], shift)[0, 0].numpy()
    dx, dy = shift[0].tolist()
    visible = np.ones((80, 80), bool)  # pixels T can know: those inside the previous view
    visible[:, max(0, 80 - dx):] = visible[:, :max(0, -dx)] = False
    visible[max(0, 80 - dy):, :] = visible[:max(0, -dy), :] = False
    assert (dx, dy) != (0, 0)
    np.testing.assert_array_equal(predicted[visible], road_after[visible])


def test_residual_net_starts_as_T_and_has_the_right_shapes(make_env):
    env = make_env("holo/Intersection-v0")
    obs, _ = env.reset(seed=0)
    net = ImageResidualNet()
    batch = {k: torch.as_tensor(np.stack([v, v]), dtype=torch.float32) for k, v in obs.items()}
    image = batch["image"] / 255.0
    action = torch.tensor([[1.0, 0.1], [-2.0, 0.0]])
    residual = net(batch["kinematics"], image, batch["goal"], action)
    assert residual.shape == (2, 1, 80, 80)
    shift = torch.tensor([[1, 2], [0, -1]])
    torch.testing.assert_close(net.predict_image(batch["kinematics"], image, batch["goal"], action, shift),
                               torch.clamp(shift_image(image, shift), 0, 1))
    # the encoders are the policy's classes
    assert type(net.image) is type(HoloFeaturesExtractor(env.observation_space).image)


def test_weighted_l1_weights_foreground_and_edges():
    target = torch.zeros(1, 1, 8, 8)
    target[..., 3:5, 3:5] = 1.0
    assert float(weighted_l1(target, target)) == 0.0
    miss_fg = target.clone()
    miss_fg[..., 3, 3] = 0.0
    miss_bg = target.clone()
    miss_bg[..., 0, 0] = 1.0
    assert float(weighted_l1(miss_fg, target)) > float(weighted_l1(miss_bg, target)) > 0


def test_hybrid_model_rollout_is_deterministic_and_follows_the_env_states(make_env):
    # at 5 Hz the simulator integrates the model's own bicycle step, so traffic-free states are exact
    env = make_env("holo/Straight-v0", simulation_frequency=5.0)
    obs, _ = env.reset(seed=1)
    u = env.unwrapped
    neighbours, _ = u.neighbour_states()
    models = [HybridWorldModel(ImageResidualNet().eval(), u.config), HybridWorldModel(None, u.config)]
    actions = [np.array([1.0, 0.0]), np.array([0.0, 0.02]), np.array([-1.0, 0.0])]
    rollouts = []
    for model in models:
        model.reset(obs, u.ego_state(), neighbours, u.goal)
        rollouts.append([model.step(a) for a in actions])
    for a, b in zip(*rollouts):  # a fresh net's residual is zero: both equal T
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
            assert a[key].shape == obs[key].shape and a[key].dtype == obs[key].dtype
    clear_traffic(env)  # without traffic the analytic states are exact
    model = HybridWorldModel(None, u.config)
    model.reset(u._observation(), u.ego_state(), np.zeros((0, 4)), u.goal)
    for a in actions:
        predicted = model.step(a)
        real, *_ = env.step(a.astype(np.float32))
        np.testing.assert_allclose(predicted["kinematics"], real["kinematics"], atol=1e-5)
        np.testing.assert_allclose(predicted["goal"], real["goal"], atol=1e-5)


def test_holo_prior_is_the_policy_rollout_and_zero_noise_keeps_it(make_env):
    from agents.holo_mppi import HoloMPPI
    from agents.planning.mppi import MPPIConfig
    from agents.planning.mppi_policy import meta_action_prior

    env = make_env("holo/Straight-v0", traffic_density=0.0)
    obs, _ = env.reset(seed=2)
    u = env.unwrapped
    planner = HoloMPPI(lambda o: 3, env, prior_type="high", setup="paper",  # the paper's g, as meta_action_prior
                       mppi_config=MPPIConfig(samples=16, noise_std=(0.0, 0.0)))
    prior = planner.rollout_prior(obs)
    # a constant meta-action through the world model is g rolled along the bicycle model
    np.testing.assert_allclose(prior, meta_action_prior(u.lane_graph, u.ego_state(), 3, 8), atol=1e-6)
    action, _ = planner.predict(obs)
    np.testing.assert_allclose(action, prior[0], atol=1e-5)  # no noise: MPPI returns the prior


def test_holo_mppi_refuses_a_path_or_a_broken_model_in_place_of_a_network(make_env):
    from stable_baselines3 import DQN

    from agents.holo_mppi import HoloMPPI
    from agents.networks.policy import policy_kwargs

    env = make_env("holo/Straight-v0", traffic_density=0.0)
    with pytest.raises(TypeError, match="load_world_model"):
        HoloMPPI(lambda o: 1, env, world_model="models/world_model.pt", prior_type="high")
    net = ImageResidualNet()
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match="world_model: 1 of its"):
        HoloMPPI(lambda o: 1, env, world_model=net, prior_type="high")
    prior = DQN("MultiInputPolicy", make_env("holo/Straight-v0", action_type="high"), buffer_size=10,
                policy_kwargs=policy_kwargs(), device="cpu")
    with torch.no_grad():
        next(prior.policy.parameters()).fill_(float("inf"))
    with pytest.raises(ValueError, match="policy: 1 of its"):
        HoloMPPI(prior, env)


@pytest.mark.parametrize("name", ["straight", "merge", "roundabout", "intersection"])
def test_holo_policy_drives_a_full_episode(make_env, name):
    from agents.holo_mppi import HoloMPPI
    from agents.planning.mppi import MPPIConfig

    env = make_env(f"holo/{name.capitalize()}-v0")
    obs, _ = env.reset(seed=0)
    # a state-dependent prior: slow down when something is close ahead, else go
    prior = lambda o: 4 if np.any((o["kinematics"][1:, 0] > 0) & (np.abs(o["kinematics"][1:, 2]) < 0.03)  # noqa: E731
                                  & (o["kinematics"][1:, 1] > 0) & (o["kinematics"][1:, 1] < 0.12)) else 3
    planner = HoloMPPI(prior, env, prior_type="high", mppi_config=MPPIConfig(samples=200))
    terminated = truncated = False
    steps = 0
    while not (terminated or truncated):
        action, _ = planner.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
    assert steps >= 5 and planner.refiner.last_result.weights.shape == (200,)


def test_world_model_cli_trains_and_resumes(tmp_path):
    from agents.training.train_world_model import main, start_indices

    assert start_indices(np.array([0, 0, 0, -1, 1, 1, -2]), 2).tolist() == [0, 1, 4]
    args = ["--out-dir", str(tmp_path), "--episodes", "2", "--updates", "3", "--batch-size", "4",
            "--checkpoint-every", "2"]
    main(args)
    assert (tmp_path / "world_model.pt").exists() and (tmp_path / "data.npz").exists()
    main([a if a != "3" else "5" for a in args] + ["--resume"])
    state = torch.load(tmp_path / "checkpoint.pt")
    assert state["updates"] == 5
    net = ImageResidualNet()
    net.load_state_dict(torch.load(tmp_path / "world_model.pt"))
    from agents.training.ship import main as ship

    ship([str(tmp_path), "--name", "wm", "--models-dir", str(tmp_path / "models")])
    record = json.loads((tmp_path / "models" / "wm.json").read_text())
    assert record["updates"] == 5 and record["command"].startswith("python -m agents.training.train_world_model --out-dir")
    net.load_state_dict(torch.load(tmp_path / "models" / "wm.pt"))


def test_world_model_cli_refuses_a_prior_that_is_not_a_finite_dqn(tmp_path):
    from stable_baselines3 import DQN, SAC

    from agents.networks.policy import policy_kwargs
    from agents.training.train_world_model import main

    prior = DQN("MultiInputPolicy", gym.make("holo/Straight-v0", action_type="high"), buffer_size=10,
                policy_kwargs=policy_kwargs(), device="cpu")
    with torch.no_grad():
        next(prior.policy.parameters()).fill_(float("inf"))
    prior.save(tmp_path / "inf.zip")
    SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10, device="cpu").save(tmp_path / "sac.zip")
    for name, message in (("inf.zip", "NaN or infinite"), ("sac.zip", "an SB3 SAC model"), ("missing.zip", "missing.zip: no such file")):
        with pytest.raises(SystemExit, match=message) as stop:
            main(["--out-dir", str(tmp_path / name[:-4]), "--prior", str(tmp_path / name), "--episodes", "1",
                  "--updates", "1", "--batch-size", "2"])
        # one line naming --prior and the path as given (SB3's own load would name missing.zip.zip)
        assert str(stop.value).startswith(f"error: --prior {tmp_path / name}: ") and "\n" not in str(stop.value)


def test_world_model_evaluation_baselines(tmp_path):
    from agents.training.evaluate_world_model import busiest_start, horizon_errors, plot_rollouts, rollout_frames
    from agents.training.train_world_model import WorldModelTrainConfig, collect

    data = collect(WorldModelTrainConfig(episodes=2, seed=7), env_id="holo/Roundabout-v0")
    errors = horizon_errors(ImageResidualNet().eval(), data, horizon=3)
    assert set(errors) == {"model", "shift", "copy"} and errors["copy"].shape == (3,)
    np.testing.assert_allclose(errors["model"], errors["shift"], atol=1e-6)  # an untrained net is T
    assert np.all(errors["shift"] <= errors["copy"] + 1e-9)  # the shift map beats copying the frame
    start = busiest_start(data, horizon=3)
    true, predicted = rollout_frames(ImageResidualNet().eval(), data, start, horizon=3)
    assert true.shape == predicted.shape == (4, 80, 80)
    np.testing.assert_array_equal(true[0], predicted[0])  # the roll-out starts from the true frame
    plot_rollouts({"Roundabout": (true, predicted)}, tmp_path / "rollout.png")
    assert (tmp_path / "rollout.png").stat().st_size > 0


def test_holo_mppi_as_an_env_wrapper(make_env):
    from agents.holo_mppi import HoloMPPI
    from agents.planning.mppi import MPPIConfig
    from wrappers import HoloMPPIControl

    base = make_env("holo/Merge-v0")
    env = HoloMPPIControl(base, HoloMPPI(lambda o: 3, base, prior_type="high", mppi_config=MPPIConfig(samples=100)))
    assert env.action_space.n == 1
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=4)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(0)
        assert info["mppi"]["prior"].shape == (8, 2) and np.isfinite(reward)
    with pytest.raises(ValueError, match="HoloMPPIControl: expected 0"):
        env.step(1)


def test_training_inputs_are_what_the_planner_feeds_the_net():
    """``planner_inputs`` (training and evaluation) equals ``HybridWorldModel.advance`` (planning)."""
    from agents.training.train_world_model import WorldModelTrainConfig, collect, planner_inputs, start_indices
    from holo_env.config import EnvConfig
    from holo_env.geometry import bicycle_step

    data = collect(WorldModelTrainConfig(episodes=1, seed=3), env_id="holo/Intersection-v0")
    starts = start_indices(data["episode"], 3)[::7][:6]
    inputs = planner_inputs(data, starts, 3)
    assert inputs["kinematics"].shape == (len(starts), 3, 10, 7)
    for j, i in enumerate(starts):
        neighbours = data["neighbours"][i]
        model = HybridWorldModel(None, EnvConfig())
        model.reset({key: data[key][i] for key in ("kinematics", "image", "goal")}, data["ego"][i],
                    neighbours[~np.isnan(neighbours[:, 0])], data["goal_world"][i])
        for k in range(3):
            np.testing.assert_allclose(inputs["kinematics"][j, k], model.kinematics[0].numpy(), atol=1e-6)
            np.testing.assert_allclose(inputs["goal"][j, k], model.goal_observation[0].numpy(), atol=1e-6)
            action = data["action"][i + k]
            moved = bicycle_step(model.ego, action, 0.2)
            np.testing.assert_array_equal(inputs["shift"][j, k], pixel_shift(model.ego[:2], moved[:2], 1.0))
            model.advance(action)
    # the traffic moved: later steps are predictions, not the recorded observations
    assert not np.allclose(inputs["kinematics"][:, 2], data["kinematics"][starts + 2])


def test_the_world_models_starting_weights_come_from_the_seed():
    from agents.training.train_world_model import initial_network

    before = torch.random.get_rng_state()
    a, b, c = initial_network(3), initial_network(3), initial_network(4)
    assert torch.equal(torch.random.get_rng_state(), before)  # the global generator untouched
    for x, y, z in zip(a.parameters(), b.parameters(), c.parameters()):
        torch.testing.assert_close(x, y)
    assert any(not torch.allclose(x, z) for x, z in zip(a.parameters(), c.parameters()))
