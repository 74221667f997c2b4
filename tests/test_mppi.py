import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from agents.planning.driving_cost import DrivingCost, DrivingCostConfig, terminal_cost
from agents.planning.mppi import MPPI, MPPIConfig, control_cost, control_rate_cost, importance_weights, shift_plan
from agents.planning.mppi_policy import MPPIPolicy, MPPIRefiner, held_prior, meta_action_plans, meta_action_prior
from benchmarks.evaluate import parse_cost
from holo_env.geometry import bicycle_step, rectangle_corners, rectangles_overlap
from holo_env.lane_graph import LaneGraph

from conftest import clear_traffic


def _polygons_intersect(a, b):
    """Independent test for convex quads (M, 4, 2): an edge crossing, or a vertex inside the other."""
    def cross(o, p, q):
        return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (q[..., 0] - o[..., 0])

    def inside(points, poly):  # points (M, 4, 2) in counter-clockwise convex poly (M, 4, 2)
        signs = np.stack([cross(poly[:, i][:, None], poly[:, (i + 1) % 4][:, None], points) for i in range(4)], -1)
        return (np.all(signs >= 0, -1) | np.all(signs <= 0, -1)).any(-1)

    hit = inside(a, b) | inside(b, a)
    for i in range(4):
        p1, p2 = a[:, i], a[:, (i + 1) % 4]
        for j in range(4):
            q1, q2 = b[:, j], b[:, (j + 1) % 4]
            d1, d2 = cross(q1, q2, p1), cross(q1, q2, p2)
            d3, d4 = cross(p1, p2, q1), cross(p1, p2, q2)
            hit |= (d1 * d2 < 0) & (d3 * d4 < 0)
    return hit


def test_sat_agrees_with_polygon_intersection_on_random_rectangles():
    rng = np.random.default_rng(0)
    m = 10_000
    ca, cb = rng.uniform(-4, 4, (m, 2)), rng.uniform(-4, 4, (m, 2))
    ha, hb = rng.uniform(-np.pi, np.pi, m), rng.uniform(-np.pi, np.pi, m)
    sa = np.stack([rng.uniform(1, 6, m), rng.uniform(0.5, 3, m)], -1)
    sb = np.stack([rng.uniform(1, 6, m), rng.uniform(0.5, 3, m)], -1)
    sat = rectangles_overlap(ca, ha, sa, cb, hb, sb)
    reference = _polygons_intersect(rectangle_corners(ca, ha, sa), rectangle_corners(cb, hb, sb))
    assert 0.2 < sat.mean() < 0.8  # both outcomes well represented
    np.testing.assert_array_equal(sat, reference)
    sat_t = rectangles_overlap(*(torch.as_tensor(x) for x in (ca, ha, sa, cb, hb, sb)))
    np.testing.assert_array_equal(sat_t.numpy(), sat)


def test_importance_weights_are_safe_under_extreme_costs():
    for costs in ([1e30, 1e30, 1e30], [0.0, 1e6, -1e6], [np.inf, 1.0, np.nan], [np.inf, np.inf],
                  [np.nan, np.nan], [-np.inf, 0.0]):
        w = importance_weights(torch.tensor(costs, dtype=torch.float64), 0.01)
        assert torch.isfinite(w).all() and float(w.sum()) == pytest.approx(1.0) and (w >= 0).all()
    w = importance_weights(torch.tensor([3.0, 1.0, np.inf]), 0.01)
    assert int(w.argmax()) == 1 and float(w[2]) == 0.0


def test_mppi_converges_on_a_toy_problem_with_known_optimum():
    """Cost ``sum (u - c)^2``, Gaussian sampling: MPPI's fixed point is the mean of
    ``exp(-J/lambda) q_0`` (the KL-regularised optimum), ``c / (1 + lambda / (2 sigma^2))`` per entry."""
    target = torch.tensor([[1.0], [-2.0], [0.5], [0.0], [1.5]])
    sigma, lam = 0.3, 0.05
    config = MPPIConfig(horizon=5, samples=2000, noise_std=(sigma,), temperature=lam,
                        control_low=(-3.0,), control_high=(3.0,), include_prior=False)
    solver = MPPI(lambda x, u: x + u, lambda x, u: ((u - target[None]) ** 2).sum((1, 2)), config, seed=0)
    optimum = target / (1 + lam / (2 * sigma**2))
    plan = torch.zeros(5, 1)
    errors = []
    for _ in range(30):
        result = solver.solve(torch.zeros(1), plan)
        plan = result.plan
        errors.append(float((plan - optimum).abs().max()))
        assert float(result.weights.sum()) == pytest.approx(1.0)
    assert errors[-1] < 0.06 and errors[-1] < 0.1 * errors[0]
    assert result.samples.shape == (2000, 5, 1) and result.states.shape == (2000, 6, 1)
    assert 10 < result.effective_sample_size < 2000


def test_mppi_keeps_bounds_and_is_reproducible():
    config = MPPIConfig(samples=64)
    make = lambda: MPPI(lambda x, u: bicycle_step(x, u), lambda x, u: -x[:, -1, 3], config, seed=3)  # noqa: E731
    a, b = make().solve(torch.tensor([0.0, 0.0, 0.0, 5.0])), make().solve(torch.tensor([0.0, 0.0, 0.0, 5.0]))
    torch.testing.assert_close(a.plan, b.plan)
    assert (a.plan[:, 0].abs() <= 5).all() and (a.plan[:, 1].abs() <= math.pi / 3 + 1e-6).all()
    assert float(a.plan[:, 0].sum()) > 2.0  # maximising the final speed: accelerate
    np.testing.assert_array_equal(shift_plan(a.plan)[-1].numpy(), [0.0, 0.0])
    with pytest.raises(ValueError, match=r"prior must have shape \(8, 2\)"):
        make().solve(torch.zeros(4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="temperature"):
        MPPIConfig(temperature=0.0)
    with pytest.raises(ValueError, match="state must be finite"):
        make().solve(torch.tensor([0.0, np.nan, 0.0, 1.0]))
    with pytest.raises(ValueError, match="no cost"):
        MPPI(lambda x, u: x, None, config).solve(torch.zeros(4))
    unseeded = [MPPI(lambda x, u: x, None, config).sample(torch.zeros(8, 2)) for _ in range(2)]
    assert not torch.equal(*unseeded)


def _point_mass_step(x, u):
    """``x = [position, speed]``, ``u = [a, delta]`` (delta unused), 5 Hz, no reversing."""
    speed = torch.clamp(x[:, 1] + 0.2 * u[:, 0], min=0.0)
    return torch.stack([x[:, 0] + 0.2 * speed, speed], 1)


def test_brake_samples_find_the_stop_the_noise_around_a_fast_prior_misses():
    """10 m/s, a wall 14 m ahead, a prior that holds the speed (16 m in the horizon): under the paper's
    noise a sample short of the wall needs a 4.4-sigma brake; the brake samples reach 8.8 m (full)
    and 12.4 m (half), and the half one, further along, wins."""
    wall = 14.0
    cost = lambda x, u: torch.where((x[:, :, 0] > wall).any(1), 1e6, 0.0) - x[:, -1, 0]  # noqa: E731
    prior, state = torch.tensor([[0.0, 0.03]] * 8), torch.tensor([0.0, 10.0])
    paper = MPPI(_point_mass_step, cost, MPPIConfig(samples=200), seed=0).solve(state, prior)
    braking = MPPI(_point_mass_step, cost, MPPIConfig(samples=200, brake_levels=(1.0, 0.5)), seed=0).solve(state, prior)
    assert float(paper.costs.min()) > 1e5 and float(braking.costs.min()) < 1e5
    assert float(braking.action[0]) == pytest.approx(-2.5, abs=1e-3)
    torch.testing.assert_close(braking.samples[1], torch.tensor([[-5.0, 0.03]] * 8))  # with the prior's steering
    torch.testing.assert_close(braking.samples[2, :, 0], torch.full((8,), -2.5))
    torch.testing.assert_close(braking.samples[3:], paper.samples[3:])  # the other draws are the paper's
    with pytest.raises(ValueError, match="brake_levels"):
        MPPIConfig(brake_levels=(0.0,))


def test_the_rate_weight_keeps_the_executed_control_when_the_prior_flips():
    """The car accelerated at +2 m/s^2; now the prior says -2 and the cost mildly prefers it. Without
    the rate weight MPPI follows the prior; with it, the samples that change the control least win
    and the first control stays well above the prior's."""
    cost = lambda x, u: 0.1 * ((u[..., 0] + 2.0) ** 2).sum(1)  # noqa: E731
    prior, state = torch.tensor([[-2.0, 0.0]] * 8), torch.tensor([0.0, 5.0])
    executed = torch.tensor([2.0, 0.0])
    jumpy = MPPI(_point_mass_step, cost, MPPIConfig(samples=200), seed=0).solve(state, prior, last_control=executed)
    smooth = MPPI(_point_mass_step, cost, MPPIConfig(samples=200, rate_weight=1.0), seed=0).solve(
        state, prior, last_control=executed)
    assert float(jumpy.action[0]) < -1.5 and float(smooth.action[0]) > float(jumpy.action[0]) + 1.0
    samples = torch.tensor([[[1.0, 0.0], [3.0, 1.0]]])
    torch.testing.assert_close(control_rate_cost(samples), torch.tensor([6.0]))  # u_{-1} = 0: 1 + (4 + 1)
    torch.testing.assert_close(control_rate_cost(samples, executed), torch.tensor([6.0]))  # 1 + (4 + 1)
    with pytest.raises(ValueError, match="rate_weight"):
        MPPIConfig(rate_weight=-0.1)


def _intersection_episode(manoeuvre):
    env = gym.make("holo/Intersection-v0")
    for seed in range(300):
        env.reset(seed=seed)
        if env.unwrapped.manoeuvre == manoeuvre:
            return env
    raise AssertionError(f"no Intersection episode asks {manoeuvre} in 300 seeds")


def test_a_meta_action_sample_takes_the_turn_the_draws_around_a_straight_prior_miss():
    """3 m before the Intersection's node at 8 m/s, the goal a left turn, a prior that holds IDLE
    (straight on, which leads elsewhere) and noise too small to bend it: every draw goes the wrong
    way; the held LANE_LEFT plan, a noise-free sample, takes the turn and gets the weight."""
    env = _intersection_episode("left")
    state = env.unwrapped.planning_state()
    graph = state.lane_graph
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    s = graph.lengths[start] - 3.0
    ego = np.array([*graph.position(np.array([start]), np.array([s]))[0],
                    float(graph.lane_heading(np.array([start]), np.array([s]))[0]), 8.0])
    config = parse_cost("linear:1:goal_lane=1:distance=road")
    cost = DrivingCost(graph, state.goal, state.neighbours[:0], state.sizes[:0], config, goal_lane=state.goal_lane)
    prior = meta_action_prior(graph, ego, 1, 8, config.dt, state.meta_action)
    step = lambda x, u: bicycle_step(x, u, config.dt)  # noqa: E731
    small = dict(samples=100, noise_std=(0.05, 0.01))
    straight = MPPI(step, cost, MPPIConfig(**small), seed=0).solve(ego, prior)
    fixed = meta_action_plans(graph, ego, [0], 8, config.dt, state.meta_action)
    turning = MPPI(step, cost, MPPIConfig(**small, meta_action_samples=(0,)), seed=0).solve(ego, prior, fixed=fixed)
    def ends(result):
        return graph.project(result.states[:, -1, :2].numpy(), result.states[:, -1, 2].numpy()).lane
    assert float(straight.costs.min()) > 1000.0  # every draw is charged as leading nowhere
    assert int(turning.costs.argmin()) == 1 and float(turning.costs[1]) < 100.0 and float(turning.weights[1]) > 0.99
    assert int(ends(turning)[1]) != int(ends(straight)[0])  # it ends on another branch of the node
    torch.testing.assert_close(turning.samples[1], torch.as_tensor(fixed[0], dtype=torch.float32))
    torch.testing.assert_close(turning.samples[2:], straight.samples[2:])  # the other draws are unchanged
    with pytest.raises(ValueError, match="meta_action_samples"):
        MPPIConfig(meta_action_samples=(5,))
    with pytest.raises(ValueError, match="fixed must have shape"):
        MPPI(step, cost, MPPIConfig(samples=2, meta_action_samples=(0,))).solve(ego, prior, fixed=np.zeros((2, 8, 2)))
    env.close()


def test_the_planner_passes_the_held_plans_of_its_meta_action_samples():
    env = _intersection_episode("left")
    config = MPPIConfig(samples=50, brake_levels=(1.0,), meta_action_samples=(0, 2))
    refiner = MPPIRefiner(env, "high", setup="paper", mppi_config=config)
    refiner(1)
    state = refiner.observe()
    plans = meta_action_plans(state.lane_graph, state.ego, [0, 2], config.horizon, refiner.cost_config.dt,
                              state.meta_action, compiled=True)
    np.testing.assert_allclose(plans, meta_action_plans(state.lane_graph, state.ego, [0, 2], config.horizon,
                                                        refiner.cost_config.dt, state.meta_action), atol=1e-9)
    torch.testing.assert_close(refiner.last_result.samples[2:4],
                               torch.clamp(torch.as_tensor(plans, dtype=torch.float32), refiner.solver.low,
                                           refiner.solver.high))
    env.close()


def test_the_meta_action_samples_are_kept_for_junctions_where_asked():
    junctions = MPPIConfig(samples=50, meta_action_samples=(0, 1, 2), meta_action_sites="junctions")
    straight = gym.make("holo/Straight-v0")
    straight.reset(seed=0)
    highway = MPPIRefiner(straight, "high", setup="paper", mppi_config=junctions)
    assert not highway.observe().lane_graph.after_fork.any()  # no fork on the highway
    assert highway.meta_action_samples(highway.observe()) == []
    env = _intersection_episode("left")
    junction = MPPIRefiner(env, "high", setup="paper", mppi_config=junctions)
    state = junction.observe()
    graph = state.lane_graph
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    ahead = list(graph.successors[start])
    assert len(ahead) == 3 and graph.after_fork[ahead].all()  # the arms of the node
    assert junction.meta_action_samples(state) == [0, 1, 2]
    assert MPPIRefiner(env, "high", setup="paper", mppi_config=MPPIConfig(samples=50, meta_action_samples=(0, 2))
                       ).meta_action_samples(state) == [0, 2]
    straight.close()
    env.close()


@pytest.fixture
def road_cost():
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [200, 0]))
    graph = LaneGraph(net)

    def make(neighbours=np.zeros((0, 4)), sizes=np.zeros((0, 2)), goal=(150.0, 0.0), **kw):
        return DrivingCost(graph, goal, neighbours, sizes, DrivingCostConfig(**kw), dtype=torch.float64)
    return make


def _straight_rollout(x0, v, steps, y=0.0):
    xs = torch.tensor([[x0 + v * 0.2 * t, y, 0.0, v] for t in range(steps + 1)], dtype=torch.float64)
    return xs[None]


def test_each_cost_term_on_constructed_states(road_cost):
    cost = road_cost()
    states = _straight_rollout(10.0, 9.0, 3, y=1.0)
    states[0, 1:, 3] = torch.tensor([9.0, 7.0, 10.0])
    controls = torch.tensor([[[1.0, 0.0], [0.0, 0.2], [-2.0, 0.0]]], dtype=torch.float64)
    t = cost.terms(states, controls)
    torch.testing.assert_close(t["speed"][0], torch.tensor([0.0, 0.4, 0.1], dtype=torch.float64))
    torch.testing.assert_close(t["accel"][0], torch.tensor([0.1, 0.0, 0.4], dtype=torch.float64))
    torch.testing.assert_close(t["steer"][0], torch.tensor([0.0, 0.004, 0.0], dtype=torch.float64))
    torch.testing.assert_close(t["lateral"][0], torch.full((3,), 0.1, dtype=torch.float64))
    assert not t["offroad"].any() and not t["collision"].any() and not t["arrived"].any()
    assert cost.terms(_straight_rollout(10.0, 9.0, 2, y=2.5), torch.zeros(1, 2, 2))["offroad"].all()
    # a neighbour parked 9.9 m ahead: the ego (5 m long, 1.8 m per step) touches it at the third step
    parked = road_cost(neighbours=np.array([[10.0 + 9.9, 0.0, 0.0, 0.0]]), sizes=np.array([[5.0, 2.0]]))
    torch.testing.assert_close(parked.terms(_straight_rollout(10.0, 9.0, 3), torch.zeros(1, 3, 2))["collision"][0],
                               torch.tensor([False, False, True]))
    # a neighbour driving ahead at the same speed never collides (constant-velocity prediction)
    ahead = road_cost(neighbours=np.array([[16.0, 0.0, 0.0, 9.0]]), sizes=np.array([[5.0, 2.0]]))
    assert not ahead.terms(_straight_rollout(10.0, 9.0, 8), torch.zeros(1, 8, 2))["collision"].any()
    # the swept arrival check: 1.8 m per step passes the goal between samples
    arriving = road_cost(goal=(12.7, 1.3))
    assert arriving.terms(_straight_rollout(10.0, 9.0, 3), torch.zeros(1, 3, 2))["arrived"][0].tolist() == [False, True, False]


def test_terminal_costs_and_early_termination(road_cost):
    d = torch.tensor([0.0, 10.0, 90.0])
    torch.testing.assert_close(terminal_cost(d, DrivingCostConfig(w_terminal=5.0)), 5.0 * d)
    torch.testing.assert_close(terminal_cost(d, DrivingCostConfig(terminal="saturated", w_terminal=1.0)),
                               torch.tensor([0.0, 50.0, 90.0]))
    with pytest.raises(ValueError, match="terminal must be one of"):
        DrivingCostConfig(terminal="quadratic")
    # one live roll-out at 9 m/s on the centre-line costs only its terminal distance
    cost = road_cost(goal=(100.0, 0.0))
    live = float(cost(_straight_rollout(10.0, 9.0, 8), torch.zeros(1, 8, 2)))
    assert live == pytest.approx(100.0 - (10.0 + 9.0 * 1.6))
    # hitting a parked car at step 3 pays the collision penalty for steps 3..8 (6 steps)
    parked = road_cost(goal=(100.0, 0.0), neighbours=np.array([[19.9, 0.0, 0.0, 0.0]]), sizes=np.array([[5.0, 2.0]]))
    crash = float(parked(_straight_rollout(10.0, 9.0, 8), torch.zeros(1, 8, 2)))
    assert crash == pytest.approx(6 * 100.0 + (100.0 - (10.0 + 9.0 * 0.6)))
    # arriving at step 2 ends the roll-out: no later cost, terminal at the arrival state
    arriving = road_cost(goal=(13.6, 0.0))
    assert float(arriving(_straight_rollout(10.0, 9.0, 8), torch.zeros(1, 8, 2))) == pytest.approx(0.0, abs=1e-9)


def test_planner_rollout_matches_the_env(make_env):
    # at 5 Hz the simulator integrates the planner's own f (at 15 Hz f is a model of it)
    env = make_env("holo/Straight-v0", traffic_density=0.0, simulation_frequency=5.0)
    env.reset(seed=2)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    controls = rng.uniform([-2, -0.05], [2, 0.05], (8, 2)).astype(np.float32)
    solver = MPPI(lambda x, c: bicycle_step(x, c, 0.2), None, MPPIConfig(dtype=torch.float64))
    predicted = solver.rollout(torch.as_tensor(u.ego_state()), torch.as_tensor(controls, dtype=torch.float64)[None])[0]
    for t in range(8):
        env.step(controls[t])
        np.testing.assert_allclose(u.ego_state(), predicted[t + 1].numpy(), atol=1e-6)


def test_priors(make_env):
    env = make_env("holo/Straight-v0", traffic_density=0.0)
    env.reset(seed=0)
    u = env.unwrapped
    prior = meta_action_prior(u.lane_graph, u.ego_state(), 3, horizon=8)
    assert prior.shape == (8, 2) and np.all(prior[:, 0] >= 0)  # FASTER accelerates
    first = u.meta_action_control(3)
    np.testing.assert_allclose(prior[0], first, rtol=1e-5)
    np.testing.assert_array_equal(held_prior([1.0, -0.2], 4), [[1.0, -0.2]] * 4)


def test_vanilla_mppi_reaches_the_goal_on_empty_straight_roads():
    env = gym.make("holo/Straight-v0", action_type="mppi", traffic_density=0.0)
    assert env.action_space == gym.spaces.Discrete(1)
    successes = 0
    for seed in range(5):
        env.reset(seed=seed)
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(0)
        successes += info["is_success"]
        assert info["mppi"]["effective_sample_size"] >= 1.0
    env.close()
    assert successes == 5


def test_mppi_policy_wraps_callables_and_sb3_models(make_env):
    from stable_baselines3 import DQN

    env = make_env("holo/Intersection-v0")
    obs, _ = env.reset(seed=0)
    idle = MPPIPolicy(lambda o: 1, env, prior_type="high", mppi_config=MPPIConfig(samples=128))
    action, state = idle.predict(obs)
    assert action.shape == (2,) and state is None and env.action_space.contains(action)
    high_env = make_env("holo/Intersection-v0", action_type="high")
    model = DQN("MultiInputPolicy", high_env, buffer_size=100, learning_starts=0)
    policy = MPPIPolicy(model, env, mppi_config=MPPIConfig(samples=128))
    assert policy.refiner.prior_type == "high"
    for _ in range(3):
        action, _ = policy.predict(obs, episode_start=np.array([False]))
        obs, *_ = env.step(action)
    assert MPPIPolicy(None, env).refiner.prior_type == "none"
    with pytest.raises(ValueError, match="pass prior_type"):
        MPPIPolicy(lambda o: 0, env)
    with pytest.raises(ValueError, match="prior_type must be one of"):
        MPPIRefiner(env, "medium")


def test_mppi_avoids_a_parked_car(make_env):
    env = make_env("holo/Straight-v0", traffic_density=0.0)
    env.reset(seed=5)
    clear_traffic(env)
    u = env.unwrapped
    from conftest import place_ego
    from holo_env.traffic import TrafficVehicle
    place_ego(env, [40.0, 4.0], 0.0, 8.0)
    blocker = TrafficVehicle(u.road, [60.0, 4.0], 0.0, 0.0)
    blocker.target_speed = 0.0
    u.road.vehicles.append(blocker)
    u._scenario.goal = np.array([120.0, 4.0])
    refiner = MPPIRefiner(env, "none")
    for _ in range(25):
        _, _, terminated, _, info = env.step(refiner())
        assert not info["crashed"] and not info["offroad"]
        if terminated:
            break
    assert u.ego.position[0] > 60.0  # it went past the parked car (around it), not just stopped


def test_the_control_term_is_the_paper_s_by_hand():
    """``C(V) = lambda sum_t U_prior_t^T Sigma^-1 v_t``; an input without noise (``inv_sigma`` 0) adds nothing."""
    prior = torch.tensor([[1.0, 0.5], [2.0, -1.0]])  # (H, A) = (2, 2)
    samples = torch.tensor([[[0.5, 1.0], [1.0, 2.0]], [[0.0, 0.0], [-1.0, 4.0]]])  # (K, H, A) = (2, 2, 2)
    inv_sigma = torch.tensor([4.0, 0.0])
    # sample 0: 4 * (1 * 0.5 + 2 * 1) = 10; sample 1: 4 * (1 * 0 + 2 * -1) = -8; times lambda = 0.5
    torch.testing.assert_close(control_cost(samples, prior, inv_sigma, 0.5), torch.tensor([5.0, -4.0]))


def test_a_device_torch_does_not_know_is_refused_by_the_config():
    with pytest.raises(ValueError, match="MPPIConfig.device: 'tpu' is not a torch device"):
        MPPIConfig(device="tpu")
