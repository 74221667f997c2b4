import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.networks.inference import BACKENDS, clear_cache, compiled_policy, compiled_residual
from agents.networks.policy import policy_kwargs
from agents.networks.world_model import ImageResidualNet


def _observations(space, n=12, seed=0):
    space.seed(seed)
    rng = np.random.default_rng(seed)
    observations = []
    for _ in range(n):
        obs = space.sample()
        obs["kinematics"][:, 0] = rng.uniform(size=10) < 0.5  # presence is 0 or 1, varying
        obs["kinematics"][0, 0] = 1.0
        observations.append(obs)
    return observations


def _tensors(obs):
    return (torch.as_tensor(obs["kinematics"], dtype=torch.float32)[None],
            torch.as_tensor(obs["image"], dtype=torch.float32)[None] / 255.0,
            torch.as_tensor(obs["goal"], dtype=torch.float32)[None])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("algorithm", ["dqn", "sac"])
def test_compiled_policy_acts_as_sb3_predict(algorithm, backend):
    from stable_baselines3 import DQN, SAC

    env = gym.make("holo/Straight-v0", action_type="high" if algorithm == "dqn" else "low")
    cls = DQN if algorithm == "dqn" else SAC
    model = cls("MultiInputPolicy", env, buffer_size=10, policy_kwargs=policy_kwargs(), device="cpu", seed=0)
    traced = compiled_policy(model, backend)
    for obs in _observations(env.observation_space):
        expected = model.predict(obs, deterministic=True)[0]
        got = traced(*_tensors(obs))[0].numpy()
        if algorithm == "dqn":
            assert int(got) == int(expected)
        else:
            np.testing.assert_allclose(got, expected, atol=1e-5)
    assert compiled_policy(lambda obs: 0) is None  # plain callables keep their own path
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_compiled_residual_equals_the_net(backend):
    torch.manual_seed(0)
    net = ImageResidualNet().eval()
    torch.nn.init.normal_(net.up1.weight, std=0.05)  # a non-zero residual
    traced = compiled_residual(net, backend)
    env = gym.make("holo/Roundabout-v0")
    for obs in _observations(env.observation_space, n=4, seed=1):
        kinematics, image, goal = _tensors(obs)
        action = torch.randn(1, 2)
        with torch.no_grad():
            torch.testing.assert_close(traced(kinematics, image, goal, action), net(kinematics, image, goal, action))
    env.close()

    assert compiled_residual(net, backend) is traced  # compiled once per model and backend
    with torch.no_grad():
        net.up1.bias.fill_(0.5)
    clear_cache()
    with torch.no_grad():
        assert torch.allclose(compiled_residual(net, backend)(kinematics, image, goal, action), net(kinematics, image, goal, action))


def test_an_unknown_backend_is_named():
    with pytest.raises(ValueError, match="inference backend must be one of"):
        compiled_residual(ImageResidualNet(), "tensorrt")


def test_an_onnx_export_is_kept_on_disk_and_reused_by_a_fresh_process(tmp_path, monkeypatch):
    """A second compile after the in-process cache is gone (a fresh process) loads the export from the
    disk cache, without exporting, and computes the same; other weights are another export."""
    monkeypatch.setenv("HOLO_MPPI_CACHE", str(tmp_path))
    torch.manual_seed(0)
    net = ImageResidualNet()
    inputs = (*_tensors(_observations(gym.make("holo/Straight-v0").observation_space, n=1)[0]), torch.zeros(1, 2))
    first = compiled_residual(net)(*inputs)
    assert len(list((tmp_path / "onnx").glob("*.onnx"))) == 1
    clear_cache()

    def no_export(*args, **kwargs):
        raise AssertionError("exported again")

    monkeypatch.setattr(torch.onnx, "export", no_export)
    torch.testing.assert_close(compiled_residual(net)(*inputs), first)
    monkeypatch.undo()
    monkeypatch.setenv("HOLO_MPPI_CACHE", str(tmp_path))
    clear_cache()
    with torch.no_grad():
        next(net.parameters()).add_(1.0)
    compiled_residual(net)(*inputs)
    assert len(list((tmp_path / "onnx").glob("*.onnx"))) == 2
    clear_cache()
    for damaged in (tmp_path / "onnx").glob("*.onnx"):  # a truncated file is exported again, not fatal
        damaged.write_bytes(damaged.read_bytes()[:100])
    torch.testing.assert_close(compiled_residual(net)(*inputs), compiled_residual(net)(*inputs))
    clear_cache()


def test_the_export_digest_follows_the_weights_and_the_constants_the_tracer_bakes_in():
    from agents.networks.inference import export_digest

    torch.manual_seed(0)
    net, example = torch.nn.Linear(2, 1), (torch.zeros(1, 2),)
    first = export_digest(net, example)
    assert export_digest(net, example) == first
    net.input_scale = 2.0  # a plain attribute a forward could read: another graph
    assert export_digest(net, example) != first
    assert export_digest(net, (torch.zeros(3, 2),)) != export_digest(net, example)


def test_a_bound_onnx_call_reads_its_buffers_in_place():
    """``OnnxFunction.bind``: the buffers updated in place between calls give what the tensor call gives."""
    torch.manual_seed(0)
    net = ImageResidualNet().eval()
    torch.nn.init.normal_(net.up1.weight, std=0.05)
    onnx = compiled_residual(net, "onnx")
    env = gym.make("holo/Intersection-v0")
    observations = _observations(env.observation_space, n=3, seed=2)
    buffers = [np.zeros(t.shape, np.float32) for t in (*_tensors(observations[0]), torch.zeros(1, 2))]
    call, output = onnx.bind(buffers)
    for obs in observations:
        tensors = (*_tensors(obs), torch.randn(1, 2))
        for buffer, tensor in zip(buffers, tensors):
            buffer[...] = tensor.numpy()
        call()
        np.testing.assert_array_equal(output, onnx(*tensors).numpy())
    with pytest.raises(ValueError, match="float32"):
        onnx.bind([b.astype(np.float64) for b in buffers])
    env.close()
