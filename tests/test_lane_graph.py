import gymnasium as gym
import numpy as np
import pytest
import torch
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import RoadNetwork

import holo_env
from holo_env.lane_graph import LaneGraph


@pytest.fixture
def graph():
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [100, 0]))
    net.add_lane("a", "b", StraightLane([0, 4], [100, 4]))
    # a quarter turn to the right (clockwise on screen) starting where lane 0 ends
    net.add_lane("b", "c", CircularLane([100, 20], 20, -np.pi / 2, 0.0, clockwise=True))
    return LaneGraph(net)


def test_structure(graph):
    assert graph.lane_ids == (("a", "b", 0), ("a", "b", 1), ("b", "c", 0))
    assert graph.left_neighbour.tolist() == [-1, 0, -1]
    assert graph.right_neighbour.tolist() == [1, -1, -1]
    assert graph.successors == ((2,), (), ())  # lane 1 ends 4 m away from the arc: not connected
    np.testing.assert_allclose(graph.lengths, [100, 100, 20 * np.pi / 2], rtol=1e-3)
    np.testing.assert_allclose(graph.widths, [4, 4, 4])


def test_projection_on_straight_and_curved_lanes(graph):
    points = np.array([[30.0, 1.0], [30.0, 3.5], [100 + 22 * np.cos(np.pi / 4), 20 - 22 * np.sin(np.pi / 4)]])
    p = graph.project(points)
    assert p.lane.tolist() == [0, 1, 2]
    np.testing.assert_allclose(p.s[:2], [30, 30])
    np.testing.assert_allclose(p.d, [1.0, -0.5, -2.0], atol=2e-3)  # outside of a right turn is to the left
    np.testing.assert_allclose(p.heading, [0, 0, np.pi / 4], atol=2e-2)
    np.testing.assert_allclose(graph.lateral_offset(points), p.d)


def test_heading_selects_the_valid_lane():
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0, 0], [100, 0]))
    net.add_lane("c", "d", StraightLane([100, 1], [0, 1]))  # opposite direction, 1 m away
    g = LaneGraph(net)
    point = np.array([[50.0, 0.8]])
    assert g.closest_lane(point).tolist() == [1]
    assert g.closest_lane(point, heading=np.array([0.0])).tolist() == [0]


def test_on_road_and_lane_queries(graph):
    points = np.array([[50, 5.9], [50, 6.1], [50, -2.1], [110, 50], [100 + 19, 20.0]])
    assert graph.on_road(points).tolist() == [True, False, False, False, True]
    lanes = np.array([2, 2])
    np.testing.assert_allclose(graph.lane_heading(lanes, np.array([0.0, 1e9])), [0.0, np.pi / 2], atol=2e-2)
    np.testing.assert_allclose(graph.position(np.array([0, 1]), np.array([10.0, 20.0]), np.array([1.0, 0.0])),
                               [[10, 1], [20, 4]])


def test_numpy_and_torch_agree(graph):
    rng = np.random.default_rng(0)
    points = rng.uniform([-10, -10], [130, 30], size=(500, 2))
    heading = rng.uniform(-np.pi, np.pi, size=500)
    p_np = graph.project(points, heading)
    p_t = graph.project(torch.as_tensor(points), torch.as_tensor(heading))
    for name in ("lane", "s", "d", "heading", "distance"):
        np.testing.assert_allclose(getattr(p_t, name).numpy(), getattr(p_np, name), atol=1e-9)
    assert torch.equal(graph.on_road(torch.as_tensor(points)), torch.as_tensor(graph.on_road(points)))
    lanes, s = p_np.lane, p_np.s
    np.testing.assert_allclose(graph.lane_heading(torch.as_tensor(lanes), torch.as_tensor(s)).numpy(),
                               graph.lane_heading(lanes, s))


def test_bad_points_raise(graph):
    with pytest.raises(ValueError, match=r"shape \(N, 2\), got \(3,\)"):
        graph.project(np.zeros(3))


@pytest.mark.parametrize("scenario", ["roundabout", "intersection", "merge"])
def test_float32_lane_ends_stay_on_their_lane(scenario):
    import gymnasium as gym

    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=0)
    g = env.unwrapped.lane_graph
    lanes = np.arange(g.num_lanes)
    for s in (g.lengths, g.lengths - 0.3, g.lengths + 5.0):
        expected_xy = g.position(lanes, s)
        expected_heading = g.lane_heading(lanes, s)
        t_lanes = torch.as_tensor(lanes)
        xy = g.position(t_lanes, torch.as_tensor(s, dtype=torch.float32))
        heading = g.lane_heading(t_lanes, torch.as_tensor(s, dtype=torch.float32))
        np.testing.assert_allclose(xy.numpy(), expected_xy, atol=2e-3)
        np.testing.assert_allclose(heading.numpy(), expected_heading, atol=1e-3)
    # integer lane numbers with an integer s get float tables, not int64 ones
    np.testing.assert_allclose(g.lane_heading(torch.tensor([3]), torch.tensor([5])).numpy(),
                               g.lane_heading(np.array([3]), np.array([5.0])), atol=1e-6)
    env.close()


def test_local_view_projects_like_the_full_graph_nearby():
    import gymnasium as gym

    env = gym.make("holo/Roundabout-v0")
    env.reset(seed=0)
    g = env.unwrapped.lane_graph
    centre = env.unwrapped.ego.position
    view = g.local(centre, 30.0)
    assert len(view._local_index) < len(g.seg_len)
    rng = np.random.default_rng(0)
    lanes = rng.integers(g.num_lanes, size=400)
    points = g.position(lanes, rng.uniform(0, 40, 400), rng.uniform(-1.5, 1.5, 400))
    near = np.linalg.norm(points - centre, axis=1) < 30.0 - 6.5
    heading = g.lane_heading(lanes, rng.uniform(0, 40, 400))
    full, local = g.project(points[near], heading[near]), view.project(points[near], heading[near])
    np.testing.assert_array_equal(local.lane, full.lane)
    np.testing.assert_allclose(local.d, full.d, atol=1e-9)
    # lanes= stays exact even for lanes outside the view
    np.testing.assert_allclose(view.project(points, lanes=lanes).d, g.project(points, lanes=lanes).d, atol=1e-9)
    with pytest.raises(ValueError, match="read-only"):
        g.seg_start[0, 0] = 1.0
    env.close()


def test_fast_lanes_match_highway_env():
    from holo_env.lanes import FastCircularLane, FastStraightLane

    rng = np.random.default_rng(1)
    slow, fast = StraightLane([3.0, -2.0], [40.0, 17.0]), FastStraightLane([3.0, -2.0], [40.0, 17.0])
    for p in rng.uniform(-30, 60, (200, 2)):
        np.testing.assert_allclose(fast.local_coordinates(p), slow.local_coordinates(p), atol=1e-9)

    rng = np.random.default_rng(0)
    for clockwise, start, end in ((True, -1.0, 0.5), (False, 2.0, -1.0), (True, 3.0, 5.5)):
        slow = CircularLane([3.0, -2.0], 12.0, start, end, clockwise=clockwise)
        fast = FastCircularLane([3.0, -2.0], 12.0, start, end, clockwise=clockwise)
        for p in rng.uniform(-30, 30, (200, 2)):
            np.testing.assert_allclose(fast.local_coordinates(p), slow.local_coordinates(p), atol=1e-9)


@pytest.mark.parametrize("env_id", sorted(holo_env.SCENARIO_ENV_IDS.values()))
def test_project_point_is_project_with_on_road_for_one_point(env_id):
    """The ego's compiled lane search: the same lane, s, d, heading, distance and on-road flag as the
    numpy projection, on the full graph (grid candidates or all segments) and on a local view."""
    env = gym.make(env_id)
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(7)
    lo, hi = graph.bounds
    for view in (graph, graph.local(env.unwrapped.ego.position, 40.0)):
        for _ in range(300):
            point, heading = rng.uniform(lo - 5.0, hi + 5.0), float(rng.uniform(-4.0, 4.0))
            want, want_on_road = view.project_with_on_road(point[None], np.array([heading]))
            got, got_on_road = view.project_point(point, heading)
            assert got_on_road == bool(want_on_road[0])
            assert got.lane.tolist() == want.lane.tolist()
            for field in ("s", "d", "heading", "distance"):
                np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=0, atol=1e-12)
    env.close()
