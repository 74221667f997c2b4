import numpy as np
import pytest

from holo_env import EnvConfig


def test_unknown_config_key_raises_with_valid_keys(make_env):
    with pytest.raises(ValueError, match=r"Unknown config key\(s\) \['trafic_density'\].*valid keys"):
        make_env("holo/Straight-v0", trafic_density=0.5)
    with pytest.raises(ValueError, match=r"Unknown reward key\(s\) \['arival'\]"):
        EnvConfig.from_kwargs(reward={"arival": 1.0})
    with pytest.raises(ValueError, match="unknown or empty"):
        EnvConfig.from_kwargs(scenarios=["highway"])
    with pytest.raises(ValueError, match="scenario_weights"):
        EnvConfig(scenarios=("merge",), scenario_weights=(1.0, 2.0))


def test_reset_rejects_unknown_scenario_option(make_env):
    env = make_env()
    with pytest.raises(ValueError, match="unknown scenario 'parking'"):
        env.reset(options={"scenario": "parking"})


@pytest.mark.parametrize("action,match", [
    (np.array([np.nan, 0.0]), "must be finite"),
    (np.array([0.0, np.inf]), "must be finite"),
    (np.zeros(3), r"shape \(2,\).*got shape \(3,\)"),
    (np.zeros((1, 2)), r"got shape \(1, 2\)"),
    (1.0, r"got shape \(\)"),
    ({"a": 1.0, "delta": 0.0}, r"numeric action of shape \(2,\).*got dict"),
    ("fast", r"numeric action.*got str"),
])
def test_bad_actions_raise(make_env, action, match):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_out_of_range_actions_are_clipped(make_env):
    env = make_env("holo/Straight-v0", traffic_density=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([50.0, -3.0]))
    np.testing.assert_allclose(info["action"], [5.0, -np.pi / 3], rtol=1e-6)


def test_step_before_reset_raises():
    from holo_env import HoloDrivingEnv

    with pytest.raises(RuntimeError, match="reset"):
        HoloDrivingEnv().step(np.zeros(2))
