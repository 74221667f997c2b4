"""Colour frames for ``render_mode="rgb_array"`` / ``"human"``: the BEV rasteriser at a finer scale."""

from __future__ import annotations

import numpy as np

from holo_env.bev import EGO, MARKING, OFFROAD, OTHER, ROAD, BirdsEyeView, ego_pixel

RENDER_SIZE = 480  # [px]
RENDER_SCALE = 0.25  # [m/px] a 120 m x 120 m window
PALETTE = {OFFROAD: (96, 140, 96), ROAD: (100, 100, 100), MARKING: (240, 240, 240),
           EGO: (60, 200, 60), OTHER: (60, 140, 230)}
GOAL_REGION_TINT = np.array([230, 200, 60])
GOAL_COLOUR = (220, 40, 40)


def render_frame(env) -> np.ndarray:
    """``(RENDER_SIZE, RENDER_SIZE, 3)`` uint8 frame of ``env`` (an ``HoloDrivingEnv``) around the ego."""
    if getattr(env, "_render_view", None) is None:
        env._render_view = BirdsEyeView(env.lane_graph, RENDER_SIZE, RENDER_SCALE)
    view: BirdsEyeView = env._render_view
    ego = env.ego
    states, sizes = env.neighbour_states()
    positions = np.vstack([states[:, :2], ego.position[None]])
    headings = np.r_[states[:, 2], ego.heading]
    all_sizes = np.vstack([sizes, [[ego.LENGTH, ego.WIDTH]]])
    values = np.r_[np.full(len(states), OTHER), EGO].astype(np.uint8)
    grey = view.render(ego.position, positions, headings, all_sizes, values)[0]
    frame = np.zeros(grey.shape + (3,), np.uint8)
    for level, colour in PALETTE.items():
        frame[grey == level] = colour

    # World coordinates of every pixel centre, for the goal overlays.
    center = ego_pixel(ego.position, RENDER_SCALE)
    idx = np.arange(RENDER_SIZE) - RENDER_SIZE // 2
    gx, gy = np.meshgrid(center[0] + idx, center[1] + idx)
    world = (np.stack([gx, gy], -1) + 0.5) * RENDER_SCALE
    lane, s_min, s_max = env._scenario.goal_region
    graph = env.lane_graph
    road_pixels = grey == ROAD
    if road_pixels.any():
        proj = graph.project_on_lane(world[road_pixels], lane)
        in_region = (proj.s >= s_min) & (proj.s <= s_max) & (np.abs(proj.d) <= 0.5 * graph.widths[lane])
        tinted = frame[road_pixels]
        tinted[in_region] = (0.5 * tinted[in_region] + 0.5 * GOAL_REGION_TINT).astype(np.uint8)
        frame[road_pixels] = tinted
    goal_disk = np.linalg.norm(world - env.goal, axis=-1) <= env.config.arrival_radius
    frame[goal_disk] = GOAL_COLOUR
    return frame


def show_frame(frame: np.ndarray, viewer=None):
    """Show a frame in a matplotlib window (``render_mode="human"``); returns the viewer handle."""
    import matplotlib.pyplot as plt

    if viewer is None:
        plt.ion()
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.set_axis_off()
        viewer = (fig, ax.imshow(frame))
    else:
        viewer[1].set_data(frame)
    viewer[0].canvas.draw_idle()
    plt.pause(0.001)
    return viewer
