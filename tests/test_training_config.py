"""What SB3 actually applies of a ``TrainConfig``: read back from the model ``make_model`` builds."""

import pytest

from dataclasses import replace

from agents.training.sb3_trainer import TrainConfig, default_config, make_envs, make_model


def build(tmp_path, **kwargs):
    # small buffer and batch: the models are built, never trained
    config = TrainConfig(n_envs=2, buffer_size=64, batch_size=64, out_dir=str(tmp_path), **kwargs)
    env = make_envs(config)
    try:
        return config, make_model(config, env)
    finally:
        env.close()


def sampled_per_collected(model) -> float:
    assert model.train_freq.unit.value == "step"
    return model.batch_size * model.gradient_steps / (model.train_freq.frequency * model.n_envs)


@pytest.fixture(scope="module")
def dqn(tmp_path_factory):
    return build(tmp_path_factory.mktemp("dqn"), algorithm="dqn")


def test_dqn_target_update_interval_is_in_env_steps(dqn):
    config, model = dqn
    assert model.n_envs == config.n_envs == 2
    # DQN._on_step counts vec steps: it updates every target_update_interval // n_envs of them
    env_steps_between_updates = max(model.target_update_interval // model.n_envs, 1) * model.n_envs
    assert env_steps_between_updates == config.target_update_interval == 10_000


def test_dqn_exploration_schedule_is_the_configs(tmp_path):
    config, model = build(tmp_path, algorithm="dqn", exploration_initial_eps=0.1, exploration_final_eps=0.02,
                          exploration_fraction=0.5)
    assert (model.exploration_initial_eps, model.exploration_final_eps, model.exploration_fraction) == (0.1, 0.02, 0.5)
    assert model.exploration_schedule(1.0) == pytest.approx(0.1)  # SB3's progress runs from 1 down to 0
    assert model.exploration_schedule(0.0) == pytest.approx(0.02)
    with pytest.raises(ValueError, match="exploration_initial_eps must be a finite number in"):
        TrainConfig(exploration_initial_eps=1.5)


def test_sac_and_dqn_realise_the_replay_ratio(dqn, tmp_path):
    sac = build(tmp_path, algorithm="sac")
    for config, model in (dqn, sac):
        # 6.4 * 2 / 64 = 0.2 gradient steps per vec step: one every 5, no rounding
        assert (model.train_freq.frequency, model.gradient_steps) == config.gradient_schedule() == (5, 1)
        assert model.batch_size == config.batch_size
        assert sampled_per_collected(model) == pytest.approx(config.replay_ratio)


@pytest.mark.parametrize("n_envs, batch_size, replay_ratio", [
    (8, 1024, 6.4), (2, 64, 6.4), (2, 8, 6.4), (3, 100, 2.0), (40, 1024, 6.4), (1, 4096, 1.0), (16, 32, 10.0)])
def test_gradient_schedule_rounds_as_documented(n_envs, batch_size, replay_ratio):
    config = TrainConfig(n_envs=n_envs, batch_size=batch_size, replay_ratio=replay_ratio)
    train_freq, gradient_steps = config.gradient_schedule()
    assert train_freq >= 1 and gradient_steps >= 1 and (train_freq == 1 or gradient_steps == 1)
    per_vec_step = replay_ratio * n_envs / batch_size
    if per_vec_step >= 1:  # whole gradient steps per vec step, the nearest
        assert abs(gradient_steps - per_vec_step) <= 0.5
    else:  # whole vec steps per gradient step, the nearest
        assert abs(train_freq - 1 / per_vec_step) <= 0.5


def test_sac_entropy_options_reach_sb3(tmp_path):
    _, model = build(tmp_path, algorithm="sac", ent_coef="auto_0.05", target_entropy="-6")
    assert model.target_entropy == -6.0
    assert float(model.log_ent_coef.detach().exp()) == pytest.approx(0.05)
    _, fixed = build(tmp_path / "fixed", algorithm="sac", ent_coef="0.01")
    assert fixed.log_ent_coef is None and float(fixed.ent_coef_tensor) == pytest.approx(0.01)


def test_sac_defaults_take_a_quarter_gradient_step_per_env_step(tmp_path):
    config = replace(default_config("sac"), n_envs=8, buffer_size=64, out_dir=str(tmp_path))
    env = make_envs(config)
    try:
        model = make_model(config, env)
    finally:
        env.close()
    assert (model.train_freq.frequency, model.gradient_steps, model.batch_size) == (1, 2, config.batch_size)
    assert model.gradient_steps / (model.train_freq.frequency * model.n_envs) == 0.25  # per env step
    assert sampled_per_collected(model) == pytest.approx(config.replay_ratio)
    assert model.target_entropy == float(config.target_entropy)
    dqn = default_config("dqn")  # the paper's: one batch of 1024 per 160 env steps
    assert (dqn.batch_size, dqn.replay_ratio) == (1024, 6.4) and dqn.out_dir == "runs/prior"


def test_the_training_evaluation_drives_the_training_env_s_traffic_profile(monkeypatch):
    import agents.training.evaluate as evaluate_module
    from agents.training.sb3_trainer import TrainConfig, evaluate

    seen = []
    monkeypatch.setattr(evaluate_module, "run_episodes", lambda policy, name, episodes, seed, action_type, kwargs:
                        seen.append((name, kwargs)) or {"success": 1.0, "return": 0.0})
    evaluate(None, TrainConfig(env_id="holo/MultiScenario-PaperTraffic-v0"), 1)
    evaluate(None, TrainConfig(), 1)
    assert [k for _, k in seen] == [{"traffic_profile": "paper"}] * 4 + [{}] * 4
    assert [n for n, _ in seen[:4]] == ["straight", "merge", "roundabout", "intersection"]


def test_a_batch_larger_than_the_replay_buffer_is_refused(tmp_path):
    with pytest.raises(ValueError, match="batch_size .* must be at most buffer_size"):
        TrainConfig(buffer_size=500, batch_size=1_000_000, out_dir=str(tmp_path))
