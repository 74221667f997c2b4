"""Joining or starting Ray, for the Ray backends (``benchmarks.ray_backend``, ``agents.sweep``)."""

from __future__ import annotations

MAX_RETRIES = 3  # per task, on the death of its worker process (Ray's default for tasks)


def connect(address: str | None, num_cpus: int) -> bool:
    """Start Ray here with ``num_cpus`` CPUs, or join the cluster at ``address`` (``"auto"``: the one
    ``ray start --head`` runs on this machine). True when this call started it (the caller shuts it
    down); False when Ray was already initialised (a test's, a notebook's), which is left as it is."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    return True
