"""The compiled loops of the traffic step and the bird's-eye view against the numpy formulas they replace."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import holo_env
from holo_env import traffic_kernels as kernels
from holo_env.bev import BirdsEyeView, ego_pixel
from holo_env.geometry import rectangles_overlap
from holo_env.traffic import _LANE_POSE_ARRAYS

ULP_RTOL = 1e-16  # below one unit in the last place: a result rounded otherwise fails


def test_py_hypot_is_cpythons_hypot():
    """CPython computes ``math.hypot`` itself; the C library's ``hypot`` (numpy's, numba's) differs
    from it in the last bit in about one case in a hundred, which the kernels must not."""
    rng = np.random.default_rng(0)
    x, y = rng.normal(0.0, 60.0, (2, 20000))
    x[:50], y[:50] = 0.0, rng.normal(0.0, 1e-310, 50)  # zeros and subnormals
    x[50:100] *= 1e200
    want = np.array([math.hypot(a, b) for a, b in zip(x.tolist(), y.tolist())])
    got = np.array([kernels.py_hypot(a, b) for a, b in zip(x.tolist(), y.tolist())])
    np.testing.assert_allclose(got, want, rtol=ULP_RTOL, atol=0)
    assert (np.hypot(x, y) != want).sum() > 10  # the library's hypot is not it: the test can fail


def test_overlapping_pairs_equal_the_separating_axis_test():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n = int(rng.integers(2, 30))
        position = rng.uniform(0.0, 25.0, (n, 2))
        heading = rng.uniform(-math.pi, math.pi, n)
        size = rng.uniform([2.0, 1.0], [8.0, 3.0], (n, 2))
        i, j = np.triu_indices(n, k=1)
        overlap = rectangles_overlap(position[i], heading[i], size[i], position[j], heading[j], size[j])
        want = np.stack([i[overlap], j[overlap]], -1)
        np.testing.assert_array_equal(kernels.overlapping_pairs(position, heading, size).reshape(-1, 2), want)


@pytest.mark.parametrize("env_id", ["holo/Merge-v0", "holo/Roundabout-v0", "holo/Intersection-v0"])
def test_lane_poses_equal_the_lane_graphs(env_id):
    """The yielding rule's route prediction: centre-line points and headings, s clamped to each lane."""
    env = gym.make(env_id, traffic_profile="paper")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(2)
    lanes = rng.integers(graph.num_lanes, size=2000)
    s = rng.uniform(-5.0, 1.1 * graph.lengths[lanes] + 5.0)
    xy, heading = kernels.route_poses(*(getattr(graph, name) for name in _LANE_POSE_ARRAYS), lanes[:, None],
                                      np.ones(len(lanes), dtype=np.int64), s[:, None])  # chains of one lane
    np.testing.assert_allclose(xy[:, 0], graph.position(lanes, s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(heading[:, 0], graph.lane_heading(lanes, s), rtol=0, atol=1e-12)
    env.close()


def test_conflicting_pairs_equal_the_numpy_test():
    rng = np.random.default_rng(3)
    length, width, distance = 7.5, 1.8, 5.0
    for _ in range(20):
        n, steps = int(rng.integers(2, 20)), 11
        xy = rng.uniform(0.0, 30.0, (n, 1, 2)) + np.cumsum(rng.normal(0.0, 1.0, (n, steps, 2)), 1)
        heading = rng.uniform(-math.pi, math.pi, (n, steps))
        close = np.linalg.norm(xy[:, None] - xy[None], axis=-1) < distance
        i, j = np.nonzero(np.triu(close.any(-1), k=1))
        size = np.array([length, width])
        overlap = rectangles_overlap(xy[i], heading[i], size, xy[j], heading[j], size).any(-1)
        want = np.stack([i[overlap], j[overlap]], -1)
        np.testing.assert_array_equal(kernels.conflicting_pairs(xy, heading, distance, length, width).reshape(-1, 2),
                                      want)


def numpy_stamp(view, center, positions, headings, sizes, values, half, offsets):
    """The numpy stamp the compiled one replaced: every pixel around a box's own whose centre is inside it."""
    n = view.shape[0]
    pix = ego_pixel(positions, 1.0)
    radius = int(np.abs(offsets).max())
    visible = np.all(np.abs(pix - center) <= half + radius, axis=1)
    pix, positions, headings, sizes, values = (a[visible] for a in (pix, positions, headings, sizes, values))
    cells = pix[:, None, :] + offsets[None]
    rel = (cells + 0.5) - positions[:, None, :]
    c, s = np.cos(headings)[:, None], np.sin(headings)[:, None]
    inside = (np.abs(c * rel[..., 0] + s * rel[..., 1]) <= 0.5 * sizes[:, None, 0]) & (
        np.abs(-s * rel[..., 0] + c * rel[..., 1]) <= 0.5 * sizes[:, None, 1])
    col, row = cells[..., 0] - center[0] + half, cells[..., 1] - center[1] + half
    inside &= (col >= 0) & (col < n) & (row >= 0) & (row < n)
    view[row[inside], col[inside]] = np.broadcast_to(values[:, None], inside.shape)[inside]
    return view


def test_the_compiled_stamp_draws_the_pixels_of_the_numpy_one():
    env = gym.make("holo/Intersection-v0")
    env.reset(seed=0)
    bev = BirdsEyeView(env.unwrapped.lane_graph, 80, 1.0)
    rng = np.random.default_rng(4)
    for _ in range(50):
        ego = rng.uniform(-30.0, 30.0, 2)
        n = int(rng.integers(1, 25))
        positions = np.vstack([ego + rng.normal(0.0, 30.0, (n - 1, 2)), ego])
        headings = rng.uniform(-math.pi, math.pi, n)
        sizes = rng.uniform([3.0, 1.5], [12.0, 3.0], (n, 2))
        values = rng.integers(100, 256, n).astype(np.uint8)
        got = bev.render(ego, positions, headings, sizes, values)[0]
        center = ego_pixel(ego, 1.0)
        want = numpy_stamp(bev.static_view(center), center, positions, headings, sizes, values, 40, bev._stamp_offsets)
        np.testing.assert_array_equal(got, want)
    env.close()


def test_every_scenario_layout_runs_on_the_compiled_lane_queries():
    """Straight, circular and sine lanes only (another kind would need ``LaneTable``'s own queries)."""
    from holo_env.lane_table import OTHER

    for env_id in sorted(holo_env.SCENARIO_ENV_IDS.values()):
        env = gym.make(env_id)
        env.reset(seed=0)
        assert not (env.unwrapped.road.lane_table.kind == OTHER).any(), env_id
        env.close()


def test_route_poses_follow_the_chain_as_the_lane_graph_does():
    """Each s along a chain of lanes on the lane it falls in (the lane lengths summed in order), past
    the last one at its end: the lane graph's position and heading there."""
    env = gym.make("holo/Intersection-v0", traffic_profile="paper")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(5)
    chains, lengths = [], []
    for _ in range(40):  # chains of 1-3 lanes along successors
        chain = [int(rng.integers(graph.num_lanes))]
        while len(chain) < rng.integers(1, 4) and graph.successors[chain[-1]]:
            chain.append(int(rng.choice(graph.successors[chain[-1]])))
        chains.append(chain + [chain[-1]] * (3 - len(chain)))
        lengths.append(len(chain))
    chains, lengths = np.array(chains), np.array(lengths)
    s = rng.uniform(-3.0, 150.0, (len(chains), 11))
    xy, heading = kernels.route_poses(*(getattr(graph, name) for name in _LANE_POSE_ARRAYS), chains, lengths, s)
    for f, (chain, count) in enumerate(zip(chains.tolist(), lengths.tolist())):
        starts = np.r_[0.0, np.cumsum(graph.lengths[chain[:count - 1]])]
        k = (s[f][:, None] > starts[None, 1:]).sum(-1)
        lanes, along = np.array(chain)[k], s[f] - starts[k]
        np.testing.assert_allclose(xy[f], graph.position(lanes, along), rtol=0, atol=1e-9)
        np.testing.assert_allclose(heading[f], graph.lane_heading(lanes, along), rtol=0, atol=1e-12)
    env.close()
