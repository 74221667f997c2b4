"""Train the high-level prior: DQN on the meta-action interface. ``python -m agents.training.train_prior --help``."""

from agents.training.sb3_trainer import main

if __name__ == "__main__":
    main("dqn", __doc__)
