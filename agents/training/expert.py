"""A traffic-aware scripted expert: the goal search of ``scripted``, with the traffic predicted.

``TrafficAwareExpert`` is privileged (it reads the lane graph, the goal and every vehicle from the
env, the other drivers' routes and IDM accelerations included) and has ``GoalSearchPolicy``'s API.
``ObservedStateExpert`` is the same search on what a car observes of the traffic (poses, speeds,
the lane graph): the ceiling of a student that sees only its observation. Each decision it:

1. rolls out every plan of ``depth`` chunks (one meta-action held for ``chunk`` steps each) with
   ``g`` and the bicycle step, as ``GoalSearchPolicy`` does;
2. predicts every other vehicle along its route, three lanes ahead, holding its current IDM
   acceleration (``holo_env.traffic.predict_along_route``: a braking leader is seen to stop), and
   crashed vehicles and obstacles where they stand;
3. marks a plan as failed at the first step where the ego's box overlaps a predicted box (SAT),
   and as in conflict where its box inflated by a margin that grows with the prediction time
   does, ignoring *followers* (vehicles behind the ego in its lane, heading its way: their IDM
   brakes for it, a constant-speed prediction would drive them into it);
4. ranks the plans in tiers: reaching the goal without a conflict (earlier first); conflict-free
   (by the route distance still to go, plus ``early_change_weight`` per lane change still needed
   at each chunk's end, so that of two ways to the goal the one that changes lanes sooner wins);
   reaching the goal after a conflict; in conflict (a later conflict first, then by the route);
   failing (later first: off the road, or colliding, also when the goal is reached in the same
   step, which the env counts as a crash);
5. returns the first meta-action of the best plan, as its **canonical label**
   (``holo_env.meta_actions.canonical_meta_action``: among meta-actions that give the same control
   now, the first of IDLE, FASTER, SLOWER, LANE_LEFT, LANE_RIGHT).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from agents.training.scripted import ARRIVED_SCORE, OFFROAD_SCORE, GoalSearchPolicy
from holo_env.geometry import rectangles_overlap, wrap_to_pi
from holo_env.meta_actions import canonical_meta_action
from holo_env.prediction import lane_paths
from holo_env.traffic import TrafficVehicle, predict_along_route

CONFLICT_SCORE = 1e5  # plans whose inflated box meets the traffic rank after every conflict-free one


class TrafficAwareExpert(GoalSearchPolicy):
    """Oracle meta-action policy that brakes, yields and waits for gaps (see the module docstring).

    :param env: a ``holo_env`` env (any wrapper; its ``unwrapped`` is read at each call).
    :param depth, chunk, lane_change_cost, lane_change_distance: as ``GoalSearchPolicy``.
    :param margin: ``(longitudinal, lateral)`` [m] added to each side of the ego's box now.
    :param margin_growth: ``(longitudinal, lateral)`` [m/s] the margin's growth with prediction time.
    :param early_change_weight: [m] score per lane change still needed, at each chunk's end.
    :param follower_lateral: [m] a vehicle behind the ego within this lateral offset ...
    :param follower_heading: [rad] ... and heading difference is a follower (ignored).
    """

    def __init__(self, env: gym.Env, depth: int = 3, chunk: int = 4, lane_change_cost: float = 15.0,
                 lane_change_distance: float = 20.0, margin: tuple[float, float] = (1.0, 0.3),
                 margin_growth: tuple[float, float] = (0.5, 0.1), early_change_weight: float = 1.0,
                 follower_lateral: float = 1.5, follower_heading: float = math.pi / 6):
        super().__init__(env, depth, chunk, lane_change_cost, lane_change_distance)
        self.margin = np.asarray(margin, float)
        self.margin_growth = np.asarray(margin_growth, float)
        self.early_change_weight = early_change_weight
        self.follower_lateral = follower_lateral
        self.follower_heading = follower_heading

    def traffic_prediction(self, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The others but followers: positions ``(M, T, 2)``, headings ``(M, T)`` at ``dt * (1..T)``
        and sizes ``(M, 2)``. Traffic follows its route (``predict_along_route``, its IDM acceleration
        held, three lanes ahead); crashed vehicles and obstacles stay where they are."""
        u = self.env.unwrapped
        road, ego = u.road, u.ego
        others = [v for v in road.vehicles if v is not ego and not self._follows(ego, v)]
        moving = [v for v in others if isinstance(v, TrafficVehicle) and not v.crashed]
        still = [v for v in others if v not in moving] + [o for o in road.objects if o.solid]
        vehicles = moving + still
        xy = np.empty((len(vehicles), steps, 2))
        heading = np.empty(xy.shape[:2])
        if moving:
            times = u.config.dt * np.arange(1, steps + 1)
            xy[:len(moving)], heading[:len(moving)] = predict_along_route(u.lane_graph, moving, times,
                                                                          lanes_ahead=3, accelerate=True)
        for i, o in enumerate(still, len(moving)):
            xy[i], heading[i] = o.position, o.heading
        sizes = np.array([[v.LENGTH, v.WIDTH] for v in vehicles]).reshape(-1, 2)
        return xy, heading, sizes

    def _follows(self, ego, vehicle) -> bool:
        forward = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        offset = vehicle.position - ego.position
        along, lateral = offset @ forward, forward[0] * offset[1] - forward[1] * offset[0]
        return (along < 0 and abs(lateral) < self.follower_lateral
                and abs(wrap_to_pi(vehicle.heading - ego.heading)) < self.follower_heading)

    def collision_steps(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first step whose end state's box overlaps a predicted one, ``T`` where none.

        :param states: ``(P, T + 1, 4)`` plan roll-outs (``rollout``).
        :return: ``(collision (P,), conflict (P,))``: with the ego's own box, and with the box
            inflated by the margin.
        """
        u = self.env.unwrapped
        steps = states.shape[1] - 1
        xy, heading, sizes = self.traffic_prediction(steps)
        if len(sizes) == 0:
            return np.full(len(states), steps), np.full(len(states), steps)
        times = u.config.dt * np.arange(1, steps + 1)
        own = np.array([u.ego.LENGTH, u.ego.WIDTH])
        first = []
        for size in (own[None], own + 2 * (self.margin + times[:, None] * self.margin_growth)):  # (1 or T, 2)
            hit = rectangles_overlap(states[:, 1:, None, :2], states[:, 1:, None, 2], size[None, :, None],
                                     xy.transpose(1, 0, 2)[None], heading.T[None], sizes[None, None]).any(-1)
            first.append(np.where(hit.any(-1), hit.argmax(-1), steps))  # (P,)
        return first[0], first[1]

    def plan_scores(self) -> np.ndarray:
        """``(P,)`` score of every plan from the current state (lower is better), in tiers:
        arrived without conflict (earlier first), conflict-free (by route to go), arrived after a
        conflict, in conflict (a later conflict first, then by route to go), failed (later first)."""
        states, arrival, offroad = self.rollout()
        steps = states.shape[1] - 1
        collision, conflict = self.collision_steps(states)
        failure = np.minimum(offroad, collision)
        # the env checks arrival and collision in one substep: reaching the goal into a vehicle fails
        arrived = (arrival < steps) & (arrival < failure)
        failed = ~arrived & (failure < steps)
        conflicted = conflict < np.where(arrived, arrival, steps)
        to_go = self.route_to_go(states[:, -1])[0]
        chunk_ends = states[:, self.chunk::self.chunk]  # (P, depth, 4)
        changes = self.route_to_go(chunk_ends.reshape(-1, 4))[1].reshape(len(states), -1)
        to_go = to_go + self.early_change_weight * np.where(np.isfinite(changes), changes, 0).sum(-1)
        score = np.where(arrived, ARRIVED_SCORE + arrival, to_go)
        # a conflict moves a plan down a tier (arrived ones above the others), a later one first
        in_conflict = np.where(arrived, CONFLICT_SCORE + arrival, 2 * CONFLICT_SCORE + to_go) - 100.0 * conflict
        score = np.where(conflicted, in_conflict, score)
        return np.where(failed, OFFROAD_SCORE - failure, score)

    def __call__(self, obs=None) -> int:
        """The meta-action to take now (canonical label)."""
        u = self.env.unwrapped
        action = int(self.plans[int(np.argmin(self.plan_scores())), 0])
        return canonical_meta_action(u.lane_graph, u.ego_state(), action, u.config.meta_action)


class ObservedStateExpert(TrafficAwareExpert):
    """``TrafficAwareExpert`` without the privileged traffic: the others are predicted from their
    observed poses and speeds along every continuation the lane graph allows, at constant speed and
    braking to a stop (``holo_env.prediction.lane_paths``, the planner's ``"lanes"`` model), and a
    plan must avoid every hypothesis. It sees the vehicles within the observation's
    ``perception_range``. Its success is what a student that imitates from its observation alone can
    reach: the part of the expert's lead that no observation-only prior can learn is the rest.

    :param braking: [m/s^2] the braking hypothesis (the planner's ``neighbour_braking``, 5 m/s^2).
    """

    def __init__(self, env: gym.Env, braking: float = 5.0, **kwargs):
        super().__init__(env, **kwargs)
        self.braking = braking

    def traffic_prediction(self, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every hypothesis of every observed vehicle but followers (and the obstacles, standing):
        positions ``(H, T, 2)``, headings ``(H, T)`` and sizes ``(H, 2)``."""
        u = self.env.unwrapped
        ego, reach = u.ego, u.config.perception_range
        others = [v for v in u.road.vehicles + [o for o in u.road.objects if o.solid]
                  if v is not ego and np.hypot(*(v.position - ego.position)) <= reach and not self._follows(ego, v)]
        if not others:
            return np.empty((0, steps, 2)), np.empty((0, steps)), np.empty((0, 2))
        states = np.array([[*v.position, v.heading, getattr(v, "speed", 0.0)] for v in others], dtype=float)
        times = u.config.dt * np.arange(1, steps + 1)
        # beyond where the ego can get within the horizon a vehicle's lane hypotheses change no plan
        reach = (max(ego.speed, 0.0) + u.config.max_accel * times[-1]) * times[-1] + ego.LENGTH
        paths = lane_paths(u.lane_graph, states, times, braking=self.braking, near=(ego.position, reach))
        # one box per (vehicle, hypothesis): a vehicle with fewer hypotheses repeats its first, and a
        # box that stays out of the ego's reach meets no plan
        sizes = np.repeat(np.array([[v.LENGTH, v.WIDTH] for v in others], dtype=float)[:, None], paths.shape[2], 1)
        distinct = (paths != paths[:, :, :1]).any(axis=(0, 3))
        distinct[:, 0] = True
        near = (np.hypot(*(paths[..., :2] - ego.position).transpose(3, 0, 1, 2)).min(0)
                <= reach + np.hypot(*sizes.transpose(2, 0, 1)))
        keep = distinct & near  # (M, G)
        paths = paths.transpose(1, 2, 0, 3)[keep]  # (H, T, 3)
        return paths[..., :2], paths[..., 2], sizes[keep]
