"""Batch-1 inference in the planner's inner loop: compiled SB3 policies and world-model residual.

HOLO-MPPI queries the prior and the image residual H times per control step, one observation at
a time. At batch 1 these small networks cost PyTorch's per-operator dispatch, not arithmetic
(the residual net is ~0.4 MFLOP). Two backends remove it:

- ``"onnx"`` (default): the module exported to ONNX (torch's TorchScript-based exporter) and run
  by ONNX Runtime on one thread, several times faster than TorchScript per call
  (``benchmarks/plan_time.py`` times both; ``benchmarks/results/table3.md``);
- ``"torchscript"``: ``torch.jit.trace`` then ``torch.jit.freeze``, about half the time of the
  eager module; the reference, and the backend of a CUDA planner.

Both take and return tensors and equal the eager modules to float rounding
(``tests/test_inference.py``). Each model is compiled once per process and backend and reused
for every planner built on it; they hold a copy of the weights, so after training a model that
was already compiled, call ``clear_cache()``. An ONNX export is also kept on disk, once per
machine (``onnx_cache_dir``: ``$HOLO_MPPI_CACHE``, else ``~/.cache/holo-mppi``), named by a digest
of the weights, the code of every module class and the torch version: a fresh process (a
benchmark worker, the first episode of a script) loads it instead of importing the exporter and
exporting again, seconds per process on this machine.

Tensors: kinematics ``(1, 10, 7)``, image ``(1, 1, 80, 80)`` in [0, 1], goal ``(1, 2)``,
low-level action ``(1, 2)`` (physical units).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import io
import os
import tempfile
import warnings
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

PolicyFunction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
BACKENDS = ("onnx", "torchscript")


def _example(kinematics_shape=(10, 7), image_shape=(1, 80, 80)) -> tuple[torch.Tensor, ...]:
    kinematics = torch.zeros(1, *kinematics_shape)
    kinematics[:, :3, 0] = 1.0  # the ego and two others present: the traced graph must not depend on it
    return kinematics, torch.zeros(1, *image_shape), torch.zeros(1, 2)


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> {backend: its function}


def clear_cache() -> None:
    """Forget every compiled model (after changing the weights of a model already compiled)."""
    _CACHE.clear()


def _compile(module: nn.Module, example: tuple[torch.Tensor, ...], backend: str) -> Callable[..., torch.Tensor]:
    if backend not in BACKENDS:
        raise ValueError(f"inference backend must be one of {BACKENDS}, got {backend!r}")
    return _onnx(module, example) if backend == "onnx" else _trace(module, example)


ONNX_OPSET = 17


def onnx_cache_dir() -> Path:
    """Where ONNX exports are kept between processes: ``$HOLO_MPPI_CACHE/onnx``, else ``~/.cache/holo-mppi/onnx``."""
    return Path(os.environ.get("HOLO_MPPI_CACHE") or Path.home() / ".cache" / "holo-mppi") / "onnx"


def export_digest(module: nn.Module, example: tuple[torch.Tensor, ...]) -> str:
    """What an export of ``module`` on ``example`` depends on: its weights and buffers, every
    submodule's plain attributes (numbers, strings: the tracer bakes them in as constants, e.g. an
    input scale), the source of every module class in it (their ``forward`` is what is traced), the
    example's shapes, the versions of torch and SB3 (whose preprocessing runs inside the SB3 heads)
    and the opset."""
    versions = f"{torch.__version__};{_version('stable-baselines3')};{ONNX_OPSET};{[tuple(x.shape) for x in example]}"
    digest = hashlib.sha256(versions.encode())
    for name, tensor in module.state_dict().items():
        digest.update(name.encode() + tensor.detach().cpu().contiguous().numpy().tobytes())
    for name, submodule in module.named_modules():
        plain = {k: v for k, v in vars(submodule).items()
                 if isinstance(v, (bool, int, float, str, tuple)) and not k.startswith("_")}
        digest.update(f"{name}:{sorted(plain.items())!r}".encode())
    for cls in sorted({type(m) for m in module.modules()}, key=lambda c: f"{c.__module__}.{c.__qualname__}"):
        digest.update(f"{cls.__module__}.{cls.__qualname__}".encode())
        try:
            digest.update(inspect.getsource(cls).encode())
        except (OSError, TypeError):  # no source (a C extension): its module's name and torch's version say it
            pass
    return digest.hexdigest()[:24]


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "none"


def _onnx_bytes(module: nn.Module, example: tuple[torch.Tensor, ...], names: list[str], cached: bool = True) -> bytes:
    """The module exported to ONNX, from the disk cache when an export with the same digest is there
    (``cached=False``: exported again, and the cache's copy replaced)."""
    path = onnx_cache_dir() / f"{export_digest(module, example)}.onnx"
    if cached and path.is_file():
        return path.read_bytes()
    buffer = io.BytesIO()
    # the TorchScript-based exporter (dynamo=False): the dynamo one needs onnxscript, a further
    # dependency, for the same graph; its deprecation and tracer warnings are not the user's concern
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), example, buffer, input_names=names, output_names=["output"],
                          dynamo=False, opset_version=ONNX_OPSET)
    data = buffer.getvalue()
    try:  # written whole, then renamed: a process reading it never sees half a file
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, delete=False, suffix=".part") as part:
            part.write(data)
        os.replace(part.name, path)
    except OSError:  # a read-only home: export per process, as without the cache
        pass
    return data


def _onnx(module: nn.Module, example: tuple[torch.Tensor, ...]) -> Callable[..., torch.Tensor]:
    """The module as an ONNX Runtime session on one thread, called with and returning tensors."""
    import onnxruntime

    names = [f"input{i}" for i in range(len(example))]
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1  # batch 1: threads only add latency
    options.log_severity_level = 3
    try:
        session = onnxruntime.InferenceSession(_onnx_bytes(module.eval(), example, names), options,
                                               providers=["CPUExecutionProvider"])
    except Exception:  # noqa: BLE001 (ONNX Runtime's own errors): a damaged cache file, exported again
        session = onnxruntime.InferenceSession(_onnx_bytes(module.eval(), example, names, cached=False), options,
                                               providers=["CPUExecutionProvider"])

    return OnnxFunction(session, names)


class OnnxFunction:
    """An ONNX Runtime session called with tensors (``fn(*tensors) -> tensor``), and ``bind`` for
    the planner's loop: the same call on fixed numpy buffers, without a conversion per call."""

    def __init__(self, session, names: list[str]):
        self.session, self.names = session, names
        self.used = {i.name for i in session.get_inputs()}  # the exporter drops unused inputs (a network without the image)

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        feeds = {n: x.detach().numpy() for n, x in zip(self.names, inputs) if n in self.used}
        return torch.from_numpy(self.session.run(None, feeds)[0])

    def bind(self, inputs: list[np.ndarray]) -> tuple[Callable[[], None], np.ndarray]:
        """``(call, output)``: ``call()`` reads ``inputs`` (C-contiguous float32 arrays of the export's
        shapes, in the order of ``__call__``'s; ONNX Runtime reads their memory, so the caller updates
        them in place) and writes the result into ``output``. ~0.1 ms less per call than ``__call__``."""
        import onnxruntime

        binding = self.session.io_binding()
        values = []  # an OrtValue on the CPU shares the array's memory: both are kept alive with the call
        for name, array in zip(self.names, inputs):
            if name in self.used:
                if array.dtype != np.float32 or not array.flags.c_contiguous:
                    raise ValueError(f"OnnxFunction.bind: {name} must be a C-contiguous float32 array, got {array.dtype}")
                values.append(onnxruntime.OrtValue.ortvalue_from_numpy(array))
                binding.bind_ortvalue_input(name, values[-1])
        spec = self.session.get_outputs()[0]
        dtype = {"tensor(float)": np.float32, "tensor(int64)": np.int64}[spec.type]
        output = np.zeros([d if isinstance(d, int) else 1 for d in spec.shape], dtype=dtype)
        values.append(onnxruntime.OrtValue.ortvalue_from_numpy(output))
        binding.bind_ortvalue_output(spec.name, values[-1])
        session, kept = self.session, (values, list(inputs))

        def call() -> None:
            session.run_with_iobinding(binding)

        call.kept = kept
        return call, output


def _cached(model: Any, backend: str, build: Callable[[], Callable[..., torch.Tensor]]):
    try:
        functions = _CACHE.setdefault(model, {})
    except TypeError:  # not weak-referenceable: no caching
        return build()
    if backend not in functions:
        functions[backend] = build()
    return functions[backend]


def _trace(module: nn.Module, example: tuple[torch.Tensor, ...]) -> Callable[..., torch.Tensor]:
    # TorchScript is deprecated in favour of torch.compile, but here (torch 2.13, CPU) compiling the
    # world model took 43 s per process and left a batch-1 call as slow as eager (1.21 vs 1.28 ms);
    # tracing halves it. The tracer's warnings are about branches
    # in nn.MultiheadAttention's argument checks; the traced graph is checked against the eager
    # modules on varied inputs in tests/test_inference.py.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(module.eval(), example, check_trace=False))


class _SB3Head(nn.Module):
    """An SB3 network on the Dict observation, called with tensors; SB3 scales uint8 images by 1/255
    inside, so the [0, 1] image is passed as 0-255."""

    def __init__(self, network: nn.Module, kind: str):
        super().__init__()
        self.network, self.kind = network, kind

    def forward(self, kinematics, image, goal):
        obs = {"kinematics": kinematics, "image": image * 255.0, "goal": goal}
        if self.kind == "dqn":
            return self.network(obs).argmax(dim=1)  # (1,) the greedy meta-action
        mean, _, _ = self.network.get_action_dist_params(obs)
        return torch.tanh(mean)  # (1, 2) SAC's deterministic action, normalised to [-1, 1]


def compiled_policy(policy: Any, backend: str = "onnx") -> PolicyFunction | None:
    """``(kinematics, image, goal) -> action`` of a deterministic SB3 DQN or SAC model, compiled.

    DQN gives the greedy meta-action ``(1,)``, SAC its normalised mean action ``(1, 2)``.
    ``None`` for anything else (plain callables keep their numpy path).
    """
    q_net, actor = getattr(policy, "q_net", None), getattr(policy, "actor", None)
    if isinstance(q_net, nn.Module) and hasattr(policy, "exploration_rate"):
        head = _SB3Head(q_net, "dqn")
    elif isinstance(actor, nn.Module) and hasattr(policy, "ent_coef"):
        head = _SB3Head(actor, "sac")
    else:
        return None
    example = _example(policy.observation_space["kinematics"].shape, policy.observation_space["image"].shape)
    return _cached(policy, backend, lambda: _compile(head, example, backend))


def compiled_residual(net: nn.Module, backend: str = "onnx") -> Callable[..., torch.Tensor]:
    """``(kinematics, image, goal, action) -> residual (1, 1, 80, 80)`` of an ``ImageResidualNet``, compiled."""
    return _cached(net, backend, lambda: _compile(net, (*_example(), torch.zeros(1, 2)), backend))
