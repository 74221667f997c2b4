"""Loading a shipped or trained model file, checked: every problem is a ``ModelError`` that names
the option, the file and what is wrong with it (instead of SB3's or torch's traceback).

``benchmarks.evaluate`` (``--prior``, ``--sac``, ``--world-model``) and ``agents.training`` (``--init``)
load their models here.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path


class ModelError(ValueError):
    """A model option names no usable model (``main`` turns it into a usage error)."""


@contextmanager
def model_errors_exit():
    """A command line's body: a ``ModelError`` ends it as ``SystemExit("error: ...")``, naming the
    option and the file, instead of a traceback."""
    try:
        yield
    except ModelError as error:
        raise SystemExit(f"error: {error}") from None


# a non-editable install (``pip install .``) ships the code only, so the README's paths do not exist there
SHIPPED_MODELS = ("the shipped models are in the repository's models/ folder, which only a source checkout has "
                  "(git clone the repository, then pip install -e . and run from its root)")
ALGORITHMS = {"prior": ("DQN", "the high-level prior, a Discrete(5) meta-action policy"),
              "sac": ("SAC", "the low-level baseline, a Box control policy")}


def existing_file(option: str, path: str) -> Path:
    """``path`` as given: SB3's ``load`` would try ``path + ".zip"`` and name that in its error instead."""
    given = Path(path)
    if given.is_file():
        return given
    hint = f" (there is {path}.zip: pass that)" if Path(f"{path}.zip").is_file() else ""
    problem = "is a directory, not a model file" if given.is_dir() else "no such file"
    raise ModelError(f"{option} {path}: {problem}{hint}; {SHIPPED_MODELS}")


def file_digest(path: str | Path) -> str:
    """12 hex digits of the SHA-256 of a model file's bytes: its identity in the resume keys of
    ``benchmarks.evaluate``, where a path alone would take another file copied over it for the old one."""
    import hashlib

    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:12]


def non_finite_tensors(state: dict) -> list[str]:
    """The names of the tensors of a state dict that hold a NaN or an infinity."""
    import torch

    return [name for name, tensor in state.items()
            if torch.is_tensor(tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]


def check_finite(option: str, path: str, state: dict) -> None:
    """``ModelError`` naming ``option``, the file and the first tensors unless every weight is finite:
    a diverged training run's model would drive an ordinary-looking row of a table."""
    bad = non_finite_tensors(state)
    if bad:
        raise ModelError(f"{option} {path}: {len(bad)} of its {len(state)} tensors hold NaN or infinite values "
                         f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): a diverged training run; "
                         "retrain it, or take an earlier checkpoint")


def check_finite_weights(name: str, module) -> None:
    """``ValueError`` naming ``name`` unless every weight of ``module`` (a ``torch.nn.Module``; anything
    else, a plain callable or ``None``, has none to check) is finite: the Python API's counterpart of
    ``check_finite``, for models built or loaded in memory."""
    state = module.state_dict() if callable(getattr(module, "state_dict", None)) else {}
    if bad := non_finite_tensors(state):
        raise ValueError(f"{name}: {len(bad)} of its {len(state)} tensors hold NaN or infinite values "
                         f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): a diverged model would plan "
                         "without a word")


def load_sb3_model(kind: str, path: str, option: str = ""):
    """The ``--prior`` (DQN, Discrete(5) actions) or ``--sac`` (SAC, Box actions) model at ``path``,
    checked (every weight finite too): ``ModelError`` naming ``option`` (default ``--<kind>``), the
    path and the problem otherwise."""
    import zipfile

    import gymnasium as gym
    from stable_baselines3 import DQN, SAC

    from holo_env.meta_actions import MetaAction

    option, (name, role) = option or f"--{kind}", ALGORITHMS[kind]
    file = existing_file(option, path)
    try:  # the saved policy class tells the algorithm apart before SB3 fails on a missing attribute
        with zipfile.ZipFile(file) as archive:
            module = json.loads(archive.read("data"))["policy_class"].get("__module__", "")
    except (zipfile.BadZipFile, KeyError, ValueError, TypeError, AttributeError, OSError) as error:
        raise ModelError(f"{option} {path}: not an SB3 model zip ({type(error).__name__}: {error})") from None
    found = next((algorithm.upper() for algorithm in ("dqn", "sac", "td3", "ddpg", "ppo", "a2c")
                  if f".{algorithm}." in f".{module}."), None)
    if found is not None and found != name:
        raise ModelError(f"{option} {path}: an SB3 {found} model; {option} takes a {name} ({role})")
    try:
        model = (DQN if name == "DQN" else SAC).load(file, device="cpu")
    except Exception as error:  # noqa: BLE001 (whatever SB3 raises, the message names the file)
        raise ModelError(f"{option} {path}: cannot be loaded as an SB3 {name} ({type(error).__name__}: {error})") \
            from None
    space = model.action_space
    fits = (isinstance(space, gym.spaces.Discrete) and space.n == len(MetaAction) if kind == "prior"
            else isinstance(space, gym.spaces.Box))
    if not fits:
        raise ModelError(f"{option} {path}: its action space is {space}; {option} takes {role}")
    state = dict(model.policy.state_dict())
    if getattr(model, "log_ent_coef", None) is not None:
        state["log_ent_coef"] = model.log_ent_coef.detach()
    check_finite(option, path, state)
    return model


def load_world_model(path: str):
    """The ``ImageResidualNet`` whose state dict is at ``path``, checked (``ModelError`` otherwise: not a
    state dict, another network's, a non-finite weight)."""
    import zipfile

    import torch

    from agents.networks.world_model import ImageResidualNet

    file = existing_file("--world-model", path)
    wanted = "--world-model takes the state dict of an agents.networks.world_model.ImageResidualNet (world_model.pt)"
    if zipfile.is_zipfile(file):
        with zipfile.ZipFile(file) as archive:
            if "policy.pth" in archive.namelist():
                raise ModelError(f"--world-model {path}: an SB3 model zip (for --prior or --sac); {wanted}")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 (a corrupt or foreign file: torch's message names no path)
        # torch's first line on a file it cannot unpickle is advice about weights_only, not the problem
        detail = "cannot unpickle it" if "Weights only load failed" in str(error) else \
            (str(error).splitlines() or [""])[0][:200]
        raise ModelError(f"--world-model {path}: not a torch state dict ({type(error).__name__}: {detail}); "
                         f"{wanted}") from None
    if not isinstance(state, dict):
        raise ModelError(f"--world-model {path}: holds a {type(state).__name__}; {wanted}")
    check_finite("--world-model", path, state)
    net = ImageResidualNet().eval()
    try:
        net.load_state_dict(state)
    except RuntimeError as error:  # the keys or shapes of another network: the first lines say which
        detail = " ".join(str(error).split())
        raise ModelError(f"--world-model {path}: does not load into agents.networks.world_model.ImageResidualNet "
                         f"({detail[:300]}{'...' if len(detail) > 300 else ''})") from None
    return net


FAMILY_NAMES = {"bc": "BC", "dagger": "DAgger", "dqn": "DQN", "sac": "SAC"}  # config "algorithm" -> row label


def model_family(path: str) -> str:
    """How a model file was trained, as the tables name it: ``"BC"``, ``"DAgger"``, ``"DAgger pooled"``
    (DAgger that also fitted other runs' states, ``--extra-data``), ``"DQN"``, or ``"<init's
    family>+DQN"`` / ``"<init's family>+DAgger"`` for DQN or DAgger started from another prior
    (``--init``); ``""`` when unknown.

    Read from the record ``agents.training.ship`` writes next to a shipped model
    (``models/<name>.json``) or from the ``config.json`` of the run directory that holds it.
    """
    file = Path(path)
    for record in (file.with_suffix(".json"), file.parent / "config.json"):
        if record.is_file() and record != file:
            try:
                data = json.loads(record.read_text())
            except (OSError, ValueError):
                continue
            config = data.get("config", data) if isinstance(data, dict) else {}
            family = FAMILY_NAMES.get(str(config.get("algorithm", "")).lower(), "")
            init = config.get("init") or ""
            if family in ("DQN", "DAgger") and init:
                start = model_family(init)
                return f"{start}+{family}" if start else family
            if family == "DAgger" and config.get("extra_data"):
                return "DAgger pooled"
            return family
    return ""
