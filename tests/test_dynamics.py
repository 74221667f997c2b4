import numpy as np
import pytest
import torch
from highway_env.vehicle.kinematics import Vehicle

from holo_env.geometry import bicycle_step

from conftest import clear_traffic


def test_bicycle_step_matches_highway_env_vehicle_step():
    rng = np.random.default_rng(0)
    for _ in range(20):
        state = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-np.pi, np.pi), rng.uniform(0, 12)])
        vehicle = Vehicle(None, state[:2].copy(), state[2], state[3])
        for _ in range(8):
            control = np.array([rng.uniform(-5, 5), rng.uniform(-np.pi / 3, np.pi / 3)])
            vehicle.act({"acceleration": control[0], "steering": control[1]})
            vehicle.step(0.2)
            state = bicycle_step(state, control, 0.2)
            np.testing.assert_allclose(state, [*vehicle.position, vehicle.heading, vehicle.speed], atol=1e-9)


@pytest.mark.parametrize("frequency", [15.0, 5.0])
def test_env_ego_moves_by_the_bicycle_model_at_the_simulation_rate(make_env, frequency):
    """The action is held over the substeps; at 5 Hz the simulator is the planner's ``f`` itself."""
    env = make_env("holo/Straight-v0", simulation_frequency=frequency)
    env.reset(seed=3)
    clear_traffic(env)
    u = env.unwrapped
    substeps = int(frequency / 5)
    state = model = u.ego_state()
    rng = np.random.default_rng(1)
    for _ in range(8):
        control = np.array([rng.uniform(-2, 2), rng.uniform(-0.05, 0.05)]).astype(np.float32).astype(np.float64)
        env.step(control.astype(np.float32))
        for _ in range(substeps):
            state = bicycle_step(state, control, 0.2 / substeps)
        np.testing.assert_allclose(u.ego_state(), state, atol=1e-6)
        model = bicycle_step(model, control, 0.2)
    # the planner's 0.2 s model stays close to the 15 Hz simulator over a 1.6 s horizon
    assert np.linalg.norm(model[:2] - u.ego_state()[:2]) < 0.5


def test_simulation_frequency_must_be_a_multiple_of_the_policy_frequency(make_env):
    with pytest.raises(ValueError, match="simulation_frequency must be a whole multiple"):
        make_env("holo/Straight-v0", simulation_frequency=7.0)


def test_bicycle_step_batched_numpy_and_torch_agree():
    rng = np.random.default_rng(2)
    state = rng.normal(size=(7, 5, 4))
    control = rng.normal(size=(7, 5, 2))
    out_np = bicycle_step(state, control)
    out_t = bicycle_step(torch.as_tensor(state), torch.as_tensor(control))
    assert out_np.shape == (7, 5, 4)
    np.testing.assert_allclose(out_t.numpy(), out_np, atol=1e-12)
    # broadcasting one state against many controls
    assert bicycle_step(state[0, 0], control[:, 0]).shape == (7, 4)


@pytest.mark.parametrize("control", [[0.0, 0.0], [2.0, 0.3]])
def test_bicycle_step_straight_and_turning(control):
    state = np.array([0.0, 0.0, 0.0, 10.0])
    nxt = bicycle_step(state, np.array(control))
    if control[1] == 0:
        np.testing.assert_allclose(nxt, [2.0, 0.0, 0.0, 10.0])
    else:
        assert nxt[1] > 0 and nxt[2] > 0  # positive steering turns towards +y (clockwise on screen)
        assert nxt[3] == pytest.approx(10.4)
