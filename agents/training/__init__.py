"""Training, evaluating and shipping the learned models: what every run shares (``runs``), the
CLIs (``train_prior``, ``train_sac``, ``train_bc``, ``train_world_model``, ``evaluate``,
``evaluate_world_model``, ``curves``, ``ship``), a run folder's ``--resume`` / ``--overwrite``
(``resume``; the options themselves come from ``agents.cli``) and the privileged scripted experts
that teach and test them (``scripted``).

Nothing is imported here, so that ``agents.training.scripted`` (torch-free) stays light."""
