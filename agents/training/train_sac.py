"""Train the end-to-end baseline: SAC on the normalised low-level interface. ``python -m agents.training.train_sac --help``."""

from agents.training.sb3_trainer import main

if __name__ == "__main__":
    main("sac", __doc__)
