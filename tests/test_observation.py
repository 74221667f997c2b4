import numpy as np
import pytest

from holo_env.bev import EGO, OTHER, ROAD, ego_pixel
from holo_env.traffic import TrafficVehicle

from conftest import SCENARIO_IDS, clear_traffic, place_ego


@pytest.mark.parametrize("name", list(SCENARIO_IDS))
def test_observations_stay_in_space_over_random_steps(make_env, name):
    env = make_env(SCENARIO_IDS[name])
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    space = env.observation_space
    for _ in range(1000):
        assert space.contains(obs), {k: (v.dtype, v.shape, v.min(), v.max()) for k, v in obs.items()}
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(reward)
        if terminated or truncated:
            obs, _ = env.reset()


def test_kinematics_frame_and_ordering(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    road = u.road
    ego = place_ego(env, [50.0, 4.0], 0.0, 6.0)
    lane = road.network.get_lane(("a", "b", 0))
    ahead = TrafficVehicle(road, [70.0, 4.0], 0.0, 8.0)      # 20 m straight ahead
    right = TrafficVehicle(road, [45.0, 8.0], 0.0, 6.0)      # 5 m behind, one lane to the right
    road.vehicles += [ahead, right]
    kin = u._observation()["kinematics"]
    np.testing.assert_allclose(kin[0], [1, 0, 0, 6 / 20, 0, 1, 0], atol=1e-6)
    # nearest first: `right` is at 6.4 m, `ahead` at 20 m
    np.testing.assert_allclose(kin[1, :3], [1, -5 / 100, 4 / 100], atol=1e-6)
    np.testing.assert_allclose(kin[2], [1, 20 / 100, 0, 2 / 20, 0, 1, 0], atol=1e-6)
    assert np.all(kin[3:] == 0)
    del lane, ego


def test_neighbours_rotate_into_the_ego_frame(make_env):
    """Ego facing north (psi = -pi/2, y down): a car 10 m north is ahead, one 4 m east is right."""
    env = make_env("holo/Intersection-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    place_ego(env, [2.0, 40.0], -np.pi / 2, 5.0)
    ahead = TrafficVehicle(u.road, [2.0, 30.0], -np.pi / 2, 7.0)   # same heading, 2 m/s faster
    right = TrafficVehicle(u.road, [6.0, 40.0], 0.0, 0.0)          # parked, facing east
    u.road.vehicles += [ahead, right]
    kin = u._observation()["kinematics"]
    # nearest first: `right` (4 m), then `ahead` (10 m)
    np.testing.assert_allclose(kin[1], [1, 0, 0.04, -5 / 20, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(kin[2], [1, 0.1, 0, 2 / 20, 0, 1, 0], atol=1e-6)


def test_ego_frame_rotates_with_heading(make_env):
    """Facing north (psi = -pi/2 in the y-down world), a goal to the west is on the ego's left."""
    env = make_env("holo/Intersection-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    place_ego(env, [2.0, 40.0], -np.pi / 2, 5.0)
    u._scenario.goal = np.array([-18.0, 40.0])  # 20 m west
    obs = u._observation()
    np.testing.assert_allclose(obs["goal"], [0.0, -0.2], atol=1e-6)
    np.testing.assert_allclose(obs["kinematics"][0, 5:], [0.0, -1.0], atol=1e-6)
    u._scenario.goal = np.array([2.0, 10.0])  # 30 m ahead
    np.testing.assert_allclose(u._observation()["goal"], [0.3, 0.0], atol=1e-6)


def test_image_shows_road_ego_and_others(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    place_ego(env, [50.3, 4.2], 0.0, 6.0)
    u.road.vehicles.append(TrafficVehicle(u.road, [62.0, 4.0], 0.0, 6.0))
    image = u._observation()["image"][0]
    assert image[40, 40] == EGO
    assert image[40, 52] == OTHER  # 12 m to the right (+x) is 12 columns to the right
    assert (image == ROAD).sum() > 300
    assert image[0, 0] == 0  # 40 m beside a 2-4 lane road is off-road


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_static_layer_moves_by_whole_pixels(make_env, name):
    """Two frames of the empty road differ exactly by the shift of the ego's pixel (the map T)."""
    env = make_env(SCENARIO_IDS[name])
    env.reset(seed=1)
    clear_traffic(env)
    u = env.unwrapped
    view = u._bev
    p0 = u.ego.position.copy()
    for delta in ([0.0, 0.0], [3.4, -1.2], [-7.9, 5.5]):
        p1 = p0 + np.asarray(delta)
        a = view.static_view(ego_pixel(p0, 1.0))
        b = view.static_view(ego_pixel(p1, 1.0))
        dx, dy = ego_pixel(p1, 1.0) - ego_pixel(p0, 1.0)
        # pixel (r, c) of b shows what a shows at (r + dy, c + dx)
        h = 80
        rs, cs = slice(max(0, -dy), min(h, h - dy)), slice(max(0, -dx), min(h, h - dx))
        shifted = a[max(0, dy):min(h, h + dy), max(0, dx):min(h, h + dx)]
        np.testing.assert_array_equal(b[rs, cs], shifted)
