"""The hybrid world model ``F_phi`` of the paper ("World model"): analytic states, learned image residual.

- The ego moves by the bicycle model (``holo_env.geometry.bicycle_step``) and the neighbours at
  constant velocity in the world frame; the kinematics and goal observations are recomputed
  from those states (``holo_env.observation``), exactly as the env computes them.
- The image is ``o_img[t+1] = T(x_t, o_t, u_t) + F_img(x_t, o_t, u_t)``: ``T`` (``shift_image``)
  moves the current image by the ego's whole-pixel translation, which is exact for the env's
  static road layer (``holo_env.bev``), and the network predicts only the residual (moving
  vehicles, newly visible road).

``ImageResidualNet`` reuses the policy's encoders (``agents.networks.policy``), adds an action encoder
and decodes the fused latent with a deconvolution decoder that has skip connections from the
image encoder's feature maps. ``HybridWorldModel`` is the small verb API the planner uses:
``reset(obs, ego, neighbours, goal)`` then ``step(action) -> obs``.

Letters: B batch; images are ``(B, 1, 80, 80)`` in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agents.networks.policy import EgoAttentionEncoder, GoalEncoder, ImageEncoder, NetworkConfig, mlp
from holo_env.bev import ego_pixel
from holo_env.config import EnvConfig
from holo_env.geometry import HALF_WHEELBASE, bicycle_step, constant_velocity
from holo_env.observation import GOAL_BOUND, goal_observation, kinematics_observation


def shift_image(image: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``T``: the view after the ego moved by ``shift`` whole pixels; unseen pixels are 0.

    :param image: ``(B, C, n, n)``; ``shift``: ``(B, 2)`` integer ``(dx, dy)`` [px] (columns, rows).
    :return: ``(B, C, n, n)`` with ``out[..., r, c] = image[..., r + dy, c + dx]``.
    """
    b, _, h, w = image.shape
    if b == 1:  # the planner's case: two slices instead of a gather
        dx, dy = (int(v) for v in shift[0])
        out = torch.zeros_like(image)
        r0, r1, c0, c1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
        if r0 < r1 and c0 < c1:
            out[..., r0:r1, c0:c1] = image[..., r0 + dy:r1 + dy, c0 + dx:c1 + dx]
        return out
    rows = torch.arange(h, device=image.device)[None, :] + shift[:, 1:2]  # (B, n)
    cols = torch.arange(w, device=image.device)[None, :] + shift[:, 0:1]
    valid = ((rows >= 0) & (rows < h))[:, :, None] & ((cols >= 0) & (cols < w))[:, None, :]  # (B, n, n)
    r = rows.clamp(0, h - 1)[:, :, None].expand(b, h, w)
    c = cols.clamp(0, w - 1)[:, None, :].expand(b, h, w)
    batch = torch.arange(b, device=image.device)[:, None, None].expand(b, h, w)
    out = image[batch, :, r, c].permute(0, 3, 1, 2)  # (B, C, n, n)
    return out * valid[:, None].to(image.dtype)


def pixel_shift(position: np.ndarray, next_position: np.ndarray, scale: float) -> np.ndarray:
    """``(..., 2)`` whole-pixel shift of the view between two ego positions (``holo_env.bev``)."""
    return ego_pixel(next_position, scale) - ego_pixel(position, scale)


def predicted_step(ego: np.ndarray, neighbours: np.ndarray, action: np.ndarray, config: EnvConfig):
    """The states ``F_phi`` predicts one control period ahead, and the view's shift: the ego by the
    bicycle model, the neighbours at constant velocity (the planner's models). Batched: ``ego``
    ``(..., 4)``, ``neighbours`` ``(..., M, 4)``, ``action`` ``(..., 2)`` physical ``[a, delta]``.

    :return: ``(next_ego (..., 4), next_neighbours (..., M, 4), shift (..., 2) int [px])``.
    """
    next_ego = bicycle_step(ego, action, config.dt)
    shift = pixel_shift(ego[..., :2], next_ego[..., :2], config.image_scale)
    return next_ego, constant_velocity(neighbours, config.dt), shift


@dataclass(frozen=True)
class WorldModelLossConfig:
    """The paper's weighted pixelwise L1 (images in [0, 1])."""

    foreground_weight: float = 4.0  # lambda_fg
    edge_weight: float = 2.0  # lambda_edge
    foreground_threshold: float = 0.55  # tau_fg
    edge_threshold: float = 0.08  # tau_edge


def weighted_l1(predicted: torch.Tensor, target: torch.Tensor, config: WorldModelLossConfig = WorldModelLossConfig()):
    """``sum w |o - o_true| / sum w`` with ``w = 1 + l_fg 1[o_true > t_fg] + l_edge 1[|grad o_true| > t_edge]``.

    :param predicted, target: ``(..., H, W)``; the gradient is a central difference (zero at borders).
    """
    gy = torch.zeros_like(target)
    gx = torch.zeros_like(target)
    gy[..., 1:-1, :] = 0.5 * (target[..., 2:, :] - target[..., :-2, :])
    gx[..., :, 1:-1] = 0.5 * (target[..., :, 2:] - target[..., :, :-2])
    weight = 1.0 + config.foreground_weight * (target > config.foreground_threshold) \
        + config.edge_weight * (torch.sqrt(gx**2 + gy**2) > config.edge_threshold)
    return (weight * (predicted - target).abs()).sum() / weight.sum()


class ImageResidualNet(nn.Module):
    """``F_img``: (kinematics, image, goal, action) -> image residual ``(B, 1, 80, 80)``."""

    def __init__(self, kinematics_shape=(10, 7), image_shape=(1, 80, 80), config: NetworkConfig = NetworkConfig(),
                 action_features: int = 16):
        super().__init__()
        if not config.image_features:
            raise ValueError("ImageResidualNet predicts the image from its encoding: NetworkConfig.image_features "
                             "must be > 0")
        self.kinematics = EgoAttentionEncoder(kinematics_shape[-1], config.kinematics_features, config.attention_heads)
        self.image = ImageEncoder(image_shape, config.image_features, config.image_channels)
        self.goal = GoalEncoder(config.goal_features, config.goal_input_scale)
        self.action = mlp([2, 32, action_features])
        c1, c2, c3 = config.image_channels
        with torch.no_grad():
            maps = self.image.feature_maps(torch.zeros(1, *image_shape))
        self._map_shapes = [tuple(m.shape[1:]) for m in maps]  # e.g. (16, 19, 19), (32, 8, 8), (32, 6, 6)
        latent = config.kinematics_features + config.image_features + config.goal_features + action_features
        self.project = nn.Sequential(nn.Linear(latent, int(np.prod(self._map_shapes[2]))), nn.ReLU())
        size2, size1, size0 = self._map_shapes[1][1], self._map_shapes[0][1], image_shape[1]
        self.up3 = nn.ConvTranspose2d(2 * c3, c2, 3, stride=1)  # 6 -> 8
        self.up2 = nn.ConvTranspose2d(2 * c2, c1, 4, stride=2, output_padding=size1 - ((size2 - 1) * 2 + 4))
        self.up1 = nn.ConvTranspose2d(2 * c1, image_shape[0], 8, stride=4,
                                      output_padding=size0 - ((size1 - 1) * 4 + 8))
        nn.init.zeros_(self.up1.weight)  # start as T alone: zero residual
        nn.init.zeros_(self.up1.bias)

    def forward(self, kinematics, image, goal, action) -> torch.Tensor:
        m1, m2, m3 = self.image.feature_maps(image)
        latent = torch.cat([self.kinematics(kinematics), self.image.linear(m3.flatten(1)), self.goal(goal),
                            self.action(action)], -1)
        x = self.project(latent).view(-1, *self._map_shapes[2])
        x = torch.relu(self.up3(torch.cat([x, m3], 1)))
        x = torch.relu(self.up2(torch.cat([x, m2], 1)))
        return self.up1(torch.cat([x, m1], 1))

    def predict_image(self, kinematics, image, goal, action, shift) -> torch.Tensor:
        """``clip(T(image) + F_img(...), 0, 1)``; ``shift`` ``(B, 2)`` from ``pixel_shift``."""
        return next_image(image, shift, self(kinematics, image, goal, action))


def next_image(image: torch.Tensor, shift: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
    """``o_img[t+1] = clip(T(image) + residual, 0, 1)`` (``T`` alone without a residual); shapes as ``shift_image``."""
    shifted = shift_image(image, shift)
    return shifted if residual is None else torch.clamp(shifted + residual, 0.0, 1.0)


class HybridWorldModel:
    """The planner's verbs over ``F_phi`` for one episode.

    The image is held as a float tensor in [0, 1] between steps, not re-quantised to the env's
    uint8 (the residual net was trained on its own unquantised predictions); ``obs`` gives it as
    the env does.

    :param net: an ``ImageResidualNet`` (``None``: ``T`` alone, no learned residual). It is put
        in eval mode and compiled for batch-1 speed once per process (``agents.networks.inference``):
        finish training it before building planners on it.
    :param config: the env's ``EnvConfig`` (observation scales, image scale, control period).
    :param backend: ``agents.networks.inference.BACKENDS`` (``"onnx"``, ``"torchscript"``), or
        ``None`` for the eager module.
    :param compiled: the states, the image shift and the observations of each step in one compiled
        call (``agents.networks.compiled_world_model.world_step``); ``False``: the reference functions.
    """

    def __init__(self, net: ImageResidualNet | None, config: EnvConfig = EnvConfig(), backend: str | None = "onnx",
                 compiled: bool = True):
        from agents.networks.inference import compiled_residual

        self.net, self.config, self.compiled = net, config, compiled
        self._residual = None if net is None else net.eval() if backend is None else compiled_residual(net, backend)
        # the observation, the control and the residual in fixed float32 buffers, the tensors
        # (kinematics, image, goal_observation) views of them: a bound ONNX call
        # (inference.OnnxFunction.bind) reads and writes them in place on the compiled path
        self.buffers: tuple[np.ndarray, ...] | None = None
        self._bound_residual = None

    def reset(self, obs: dict, ego: np.ndarray, neighbours: np.ndarray, goal: np.ndarray) -> None:
        """Start from the env's observation and states (ego ``(4,)``, neighbours ``(M, 4)``, goal ``(2,)``)."""
        self.ego = np.asarray(ego, dtype=float).copy()
        self.neighbours = np.asarray(neighbours, dtype=float).reshape(-1, 4).copy()
        self.goal = np.asarray(goal, dtype=float)
        kinematics = np.asarray(obs["kinematics"], dtype=np.float32)[None]  # (1, V, F)
        image = np.asarray(obs["image"], dtype=np.float32)[None] / np.float32(255.0)  # (1, 1, n, n)
        goal_observation = np.asarray(obs["goal"], dtype=np.float32)[None]  # (1, 2)
        if self.buffers is None or self.buffers[0].shape != kinematics.shape or self.buffers[1].shape != image.shape:
            self.buffers = (np.empty_like(kinematics), np.empty_like(image), np.empty_like(goal_observation),
                            np.zeros((1, 2), np.float32))
            self._views = tuple(torch.from_numpy(b) for b in self.buffers[:3])
            self._bound_residual = None
            if self.compiled and hasattr(self._residual, "bind"):
                self._bound_residual = self._residual.bind(list(self.buffers))
        self._write(image[0, 0], kinematics[0], goal_observation[0])

    def _write(self, image: np.ndarray, kinematics: np.ndarray, goal_observation: np.ndarray) -> None:
        """The observation into the buffers, and the tensors the views of them (made once with the buffers;
        the reference path's ``advance`` replaces the tensors, the next ``reset`` restores the views)."""
        kin, img, goal, _ = self.buffers
        kin[0], img[0, 0], goal[0] = kinematics, image, goal_observation
        self.kinematics, self.image, self.goal_observation = self._views

    @property
    def obs(self) -> dict:
        """The predicted observation as the env gives it (numpy, uint8 image)."""
        return {"kinematics": self.kinematics[0].numpy().copy(),
                "image": (self.image[0] * 255.0).round().to(torch.uint8).numpy(),
                "goal": self.goal_observation[0].numpy().copy()}

    @torch.no_grad()
    def advance(self, action) -> None:
        """Advance by one control period under low-level ``action`` ``[a, delta]`` (physical units)."""
        cfg = self.config
        action = np.asarray(action, dtype=float).reshape(2)
        if self.compiled:
            return self._advance_compiled(action)
        next_ego, self.neighbours, shift = predicted_step(self.ego, self.neighbours, action, cfg)
        shift = torch.as_tensor(shift)[None]
        residual = None
        if self._residual is not None:
            control = torch.as_tensor(action, dtype=torch.float32)[None]
            residual = self._residual(self.kinematics, self.image, self.goal_observation, control)
        self.ego, self.image = next_ego, next_image(self.image, shift, residual)
        self.kinematics = torch.from_numpy(kinematics_observation(self.ego, self.neighbours, cfg))[None]
        self.goal_observation = torch.from_numpy(goal_observation(self.ego, self.goal, cfg))[None]

    def _advance_compiled(self, action: np.ndarray) -> None:
        from agents.networks.compiled_world_model import world_step

        cfg = self.config
        residual = np.zeros((0, 0), np.float32)
        if self._bound_residual is not None:
            call, output = self._bound_residual
            self.buffers[3][0] = action
            call()
            residual = output[0, 0]
        elif self._residual is not None:
            control = torch.as_tensor(action, dtype=torch.float32)[None]
            residual = self._residual(self.kinematics, self.image, self.goal_observation, control)[0, 0].numpy()
        self.ego, self.neighbours, image, kinematics, goal = world_step(
            self.ego, self.neighbours, action, self.buffers[1][0, 0], residual, self.goal, cfg.dt,
            HALF_WHEELBASE, cfg.image_scale, cfg.max_vehicles, cfg.perception_range, cfg.position_scale,
            cfg.speed_scale, GOAL_BOUND)
        self._write(image, kinematics, goal)

    def step(self, action) -> dict:
        """``advance(action)``, then the predicted observation."""
        self.advance(action)
        return self.obs
