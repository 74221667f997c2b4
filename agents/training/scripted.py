"""A scripted meta-action policy that knows the goal: receding-horizon search on the lane graph.

It is privileged (it reads the lane graph, the ego state and the world goal from the env) and it
ignores traffic: it exists to show that the meta-action space can reach every goal (a test holds
it to 95% success per scenario on empty roads) and to provide demonstrations.

Each decision enumerates every plan of ``depth`` chunks, each chunk one meta-action held for
``chunk`` steps (``5 ** depth`` plans), rolls them all out at once with the analytic model
(``g`` then the bicycle step, no traffic) and executes the first meta-action of the best plan.
A plan is scored by, in order: reaching the goal (earlier is better), leaving the road (later is
better), then the route distance to the goal from where it ends: the length along lanes to the
goal plus ``lane_change_cost`` per lane change or branch choice (``route_cost_to_go``), or a
large score when too little road is left for the lane changes still needed
(``lane_change_distance`` each) or the goal is behind.
"""

from __future__ import annotations

import heapq
import itertools

import gymnasium as gym
import numpy as np

from holo_env.geometry import bicycle_step, point_segment_distance
from holo_env.lane_graph import LaneGraph
from holo_env.meta_actions import MetaAction, meta_action_control

ARRIVED_SCORE = -1e6  # [m] plans that reach the goal rank first (earlier better)
OFFROAD_SCORE = 1e6  # [m] plans that leave the road rank last (later better)
MISSED_SCORE = 1e4  # [m] plans ending where the goal can no longer be reached


def route_cost_to_go(graph: LaneGraph, goal_lane: int, goal_s: float,
                     lane_change_cost: float) -> tuple[np.ndarray, np.ndarray]:
    """Route from the *start* of each lane to the goal (Dijkstra from the goal).

    Following a lane costs its length; moving to ``left_choice`` / ``right_choice`` costs
    ``lane_change_cost`` and no distance (lateral lanes share their longitudinal coordinate).

    :return: ``(along (L,), changes (L,))``: the distance along lanes [m] and the number of lane
        changes or branch choices on the cheapest route; ``inf`` where the goal is unreachable.
    """
    n = graph.num_lanes
    predecessors: list[list[tuple[int, float, int]]] = [[] for _ in range(n)]
    for lane in range(n):
        for nxt in graph.successors[lane]:
            predecessors[nxt].append((lane, float(graph.lengths[lane]), 0))
        for side in (graph.left_choice[lane], graph.right_choice[lane]):
            if side != lane:
                predecessors[side].append((lane, 0.0, 1))
    cost, along, changes = np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)
    cost[goal_lane], along[goal_lane], changes[goal_lane] = goal_s, goal_s, 0
    queue = [(goal_s, goal_lane)]
    while queue:
        c, lane = heapq.heappop(queue)
        if c > cost[lane]:
            continue
        for prev, length, change in predecessors[lane]:
            new = c + length + change * lane_change_cost
            if new < cost[prev]:
                cost[prev], along[prev], changes[prev] = new, along[lane] + length, changes[lane] + change
                heapq.heappush(queue, (new, prev))
    return along, changes


class GoalSearchPolicy:
    """Oracle meta-action policy for one env (see the module docstring).

    :param env: a ``holo_env`` env (any wrapper; its ``unwrapped`` is read at each call).
    :param depth: chunks per plan; ``chunk``: steps per chunk.
    :param lane_change_cost: [m] route cost of one lane change or branch choice.
    """

    def __init__(self, env: gym.Env, depth: int = 3, chunk: int = 4, lane_change_cost: float = 15.0,
                 lane_change_distance: float = 20.0):
        if depth < 1 or chunk < 1:
            raise ValueError(f"GoalSearchPolicy: depth and chunk must be >= 1, got {depth}, {chunk}")
        self.env = env
        self.chunk = chunk
        self.lane_change_cost = lane_change_cost
        self.lane_change_distance = lane_change_distance
        self.plans = np.array(list(itertools.product(range(len(MetaAction)), repeat=depth)))  # (P, depth)
        self._episode_key = None

    def _route(self) -> tuple[np.ndarray, np.ndarray]:
        u = self.env.unwrapped
        key = (id(u._scenario), tuple(u.goal))
        if key != self._episode_key:
            lane = u._scenario.goal_region[0]
            goal_s = float(u.lane_graph.project_on_lane(u.goal[None], lane).s[0])
            self._route_cache = route_cost_to_go(u.lane_graph, lane, goal_s, self.lane_change_cost)
            self._goal_lane, self._goal_s = lane, goal_s
            self._episode_key = key
        return self._route_cache

    def rollout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every plan rolled out from the current state with ``g`` and the bicycle step, no traffic.

        :return: ``(states (P, T + 1, 4), arrival (P,), offroad (P,))``: the states from now on,
            and the step at which each plan first reaches the goal / leaves the road (``T`` =
            never; step ``t`` is the move from ``states[:, t]`` to ``states[:, t + 1]``).
        """
        u = self.env.unwrapped
        graph, goal, radius = u.lane_graph, u.goal, u.config.arrival_radius
        n_plans, steps = len(self.plans), self.plans.shape[1] * self.chunk
        states = np.empty((n_plans, steps + 1, 4))
        states[:, 0] = u.ego_state()
        arrival, offroad = np.full(n_plans, steps), np.full(n_plans, steps)
        for t in range(steps):
            controls = meta_action_control(graph, states[:, t], self.plans[:, t // self.chunk], u.config.meta_action)
            states[:, t + 1] = bicycle_step(states[:, t], controls, u.config.dt)
            arrived = point_segment_distance(goal, states[:, t, :2], states[:, t + 1, :2]) <= radius
            arrival = np.where(arrived & (arrival == steps), t, arrival)
            offroad = np.where(~graph.on_road(states[:, t + 1, :2]) & (offroad == steps), t, offroad)
        return states, arrival, offroad

    def route_to_go(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route distance to the goal from ``states`` ``(N, 4)`` (see the module docstring).

        :return: ``(to_go (N,), changes (N,))``: the score [m] (``MISSED_SCORE`` and up where too
            late or unreachable) and the lane changes still needed (``inf`` where unreachable).
        """
        graph, radius = self.env.unwrapped.lane_graph, self.env.unwrapped.config.arrival_radius
        along, changes = self._route()
        proj = graph.project(states[:, :2], states[:, 2])
        remaining = along[proj.lane] - proj.s  # [m] still to drive along lanes
        n_changes = changes[proj.lane]
        with np.errstate(invalid="ignore"):  # inf - inf where the goal is unreachable
            to_go = remaining + n_changes * self.lane_change_cost
            # Too late: past the goal, or too little road left for the lane changes still needed.
            shortfall = n_changes * self.lane_change_distance - remaining
        late = np.isfinite(remaining) & ((remaining < -radius) | (shortfall > 0))
        to_go = np.where(late, MISSED_SCORE + np.maximum(shortfall, -remaining), to_go)
        return np.where(np.isfinite(to_go), to_go, MISSED_SCORE * 2), n_changes

    @staticmethod
    def rank(arrival: np.ndarray, failure: np.ndarray, to_go: np.ndarray, steps: int) -> np.ndarray:
        """``(P,)`` scores, lower is better: arrived (earlier first), then neither (``to_go``), then
        failed (later first). ``arrival``, ``failure``: first step of each event, ``steps`` = never."""
        arrived = (arrival < steps) & (arrival <= failure)  # arriving and failing in one step: arrived
        failed = ~arrived & (failure < steps)
        return np.where(arrived, ARRIVED_SCORE + arrival, np.where(failed, OFFROAD_SCORE - failure, to_go))

    def plan_scores(self) -> np.ndarray:
        """``(P,)`` score of every plan from the current state (lower is better)."""
        states, arrival, offroad = self.rollout()
        return self.rank(arrival, offroad, self.route_to_go(states[:, -1])[0], states.shape[1] - 1)

    def __call__(self, obs=None) -> int:
        """The meta-action to take now."""
        return int(self.plans[int(np.argmin(self.plan_scores())), 0])

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style ``predict`` for a single env."""
        return np.array(self()), state
