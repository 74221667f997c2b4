"""The paper's policy network as an SB3 features extractor, and its encoders (reused by the world model).

``HoloFeaturesExtractor`` maps the Dict observation to ``64 + 64 + 16`` features:

- kinematics ``(B, 10, 7)`` -> ``EgoAttentionEncoder``: separate ego and others embeddings, then
  two-head attention of the ego over all present vehicles (absent rows, ``presence == 0``, are
  masked), as in Leurent & Mercat (2019), "Social attention for autonomous decision-making in
  dense traffic". Permutation-invariant in the other vehicles;
- image ``(B, 1, 80, 80)`` (SB3 scales uint8 images to [0, 1] before the extractor) ->
  ``ImageEncoder``: three convolutions and a linear layer;
- goal ``(B, 2)`` -> ``GoalEncoder``: a small MLP.

The ``[128, 64]`` head is SB3's ``net_arch`` (``policy_kwargs()`` gives both).
Letters: B batch, V vehicles (10), F features (7).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the encoders; defaults are the paper's output sizes (64 / 64 / 16, head [128, 64])."""

    kinematics_features: int = 64  # output size of the ego-attention encoder of the vehicle rows
    attention_heads: int = 2  # heads of that attention (kinematics_features must be a multiple)
    image_features: int = 64  # 0: no image encoder (kinematics and goal only: a ~30x cheaper update)
    image_channels: tuple[int, int, int] = (16, 32, 32)  # a lean CNN: the image dominates training cost
    goal_features: int = 16  # output size of the goal encoder
    goal_input_scale: float = 1.0  # the goal observation (metres / 100) is multiplied by this before the encoder
    head: tuple[int, ...] = (128, 64)  # hidden sizes of the MLP head on the features (SB3's net_arch)

    def __post_init__(self):
        if self.kinematics_features % self.attention_heads:
            raise ValueError(f"NetworkConfig: kinematics_features ({self.kinematics_features}) must be a "
                             f"multiple of attention_heads ({self.attention_heads})")
        if self.image_features < 0:
            raise ValueError(f"NetworkConfig: image_features must be >= 0 (0: no image), got {self.image_features}")


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


class EgoAttentionEncoder(nn.Module):
    """``(B, V, F)`` vehicle rows (row 0 the ego) -> ``(B, D)``.

    The ego attends (``heads`` heads) over the embeddings of every present vehicle, itself
    included, and the result is added to its own embedding.
    """

    def __init__(self, n_features: int, dim: int = 64, heads: int = 2):
        super().__init__()
        self.ego_embedding = mlp([n_features, dim, dim])
        self.others_embedding = mlp([n_features, dim, dim])
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.out_dim = dim

    def forward(self, vehicles: torch.Tensor) -> torch.Tensor:
        ego = self.ego_embedding(vehicles[:, :1])  # (B, 1, D)
        others = self.others_embedding(vehicles[:, 1:])  # (B, V-1, D)
        keys = torch.cat([ego, others], 1)  # (B, V, D)
        absent = vehicles[..., 0] < 0.5
        absent[:, 0] = False  # the ego is always there (keeps every softmax defined)
        attended, _ = self.attention(ego, keys, keys, key_padding_mask=absent, need_weights=False)
        return (ego + attended)[:, 0]


class ImageEncoder(nn.Module):
    """``(B, C, 80, 80)`` in [0, 1] -> ``(B, D)``: three strided convolutions and a linear layer."""

    def __init__(self, image_shape: tuple[int, int, int], dim: int = 64, channels=(16, 32, 32)):
        super().__init__()
        c1, c2, c3 = channels
        # One flat Sequential (parameter names convolutions.0 / .2 / .4): trained models depend on them.
        self.convolutions = nn.Sequential(
            nn.Conv2d(image_shape[0], c1, 8, stride=4), nn.ReLU(),  # 80 -> 19
            nn.Conv2d(c1, c2, 4, stride=2), nn.ReLU(),  # 19 -> 8
            nn.Conv2d(c2, c3, 3, stride=1), nn.ReLU(),  # 8 -> 6
        )
        with torch.no_grad():
            flat = self.feature_maps(torch.zeros(1, *image_shape))[-1].flatten(1).shape[1]
        self.linear = nn.Sequential(nn.Linear(flat, dim), nn.ReLU())
        self.out_dim = dim

    def feature_maps(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The three convolutions' outputs after their ReLU (the world model's decoder skips from them)."""
        maps, x = [], image
        for layer in self.convolutions:
            x = layer(x)
            if isinstance(layer, nn.ReLU):
                maps.append(x)
        return maps

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.linear(self.feature_maps(image)[-1].flatten(1))


class GoalEncoder(nn.Module):
    """``(B, 2)`` -> ``(B, D)``; the goal is first multiplied by ``input_scale``.

    Why a scale: the observation is the goal in metres / 100, so a lane (4 m) is 0.04 and the
    arrival radius 0.015, far below the unit scale of a fresh network's first layer.
    """

    def __init__(self, dim: int = 16, input_scale: float = 1.0):
        super().__init__()
        self.net = mlp([2, 32, dim])
        self.input_scale = input_scale
        self.out_dim = dim

    def forward(self, goal: torch.Tensor) -> torch.Tensor:
        return self.net(goal * self.input_scale)


class HoloFeaturesExtractor(BaseFeaturesExtractor):
    """SB3 features extractor for ``holo_env``'s Dict observation (see the module docstring).

    :param observation_space: the env's ``Dict`` space (``kinematics``, ``image``, ``goal``).
    :param config: a ``NetworkConfig`` or a dict of its fields (what SB3 saves with the model).
    """

    def __init__(self, observation_space: spaces.Dict, config: NetworkConfig | dict | None = None):
        config = NetworkConfig(**config) if isinstance(config, dict) else (config or NetworkConfig())
        keys = {"kinematics", "image", "goal"}
        if not isinstance(observation_space, spaces.Dict) or set(observation_space.spaces) != keys:
            raise ValueError(f"HoloFeaturesExtractor needs a Dict space with keys {sorted(keys)}, got "
                             f"{observation_space}")
        kin = observation_space["kinematics"].shape
        image = observation_space["image"].shape
        dim = config.kinematics_features + config.image_features + config.goal_features
        super().__init__(observation_space, features_dim=dim)
        self.kinematics = EgoAttentionEncoder(kin[-1], config.kinematics_features, config.attention_heads)
        # image_features 0: the image is left unread (and never converted or encoded)
        self.image = ImageEncoder(image, config.image_features, config.image_channels) \
            if config.image_features else None
        self.goal = GoalEncoder(config.goal_features, config.goal_input_scale)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = [self.kinematics(observations["kinematics"]), self.goal(observations["goal"])]
        if self.image is not None:
            parts.insert(1, self.image(observations["image"]))
        return torch.cat(parts, -1)


def policy_kwargs(config: NetworkConfig = NetworkConfig()) -> dict:
    """``policy_kwargs`` for SB3's ``MultiInputPolicy`` with the paper's network."""
    fields = asdict(config)
    head = list(fields.pop("head"))
    return {"features_extractor_class": HoloFeaturesExtractor,
            "features_extractor_kwargs": {"config": {**fields, "head": tuple(head)}},
            "net_arch": head}
