"""How an mvs2d ONNX model is run: execution providers, precisions, and the choice between them.

Both sides use this one definition: the exporter measures each reduced-precision path with it
(``model_export.validation``) and the engine serves with it, so what was validated is what runs.

Paths (``provider/precision``):
- ``cpu/fp32``: onnxruntime's own CPU provider.
- ``openvino/fp32``, ``openvino/bf16``: OpenVINO's CPU plugin with ``INFERENCE_PRECISION_HINT``
  f32 or bf16: through the OpenVINO execution provider (PyPI ``onnxruntime-ep-openvino``, a
  plugin of the stock onnxruntime) where it offers this CPU (Intel only), else through OpenVINO's
  own runtime (:mod:`mvs2d_contract.openvino_runtime`). bf16 exists only where OpenVINO reports
  the CPU's native bf16 (AMX, or AVX512-BF16).
- ``cpu/int8``, ``openvino/int8``: a model file quantised to int8 (QDQ) runs int8 and nothing
  else; an fp32 file never runs int8.

``auto`` picks the fastest path this machine can run that is exact (fp32) or validated for this
model (its recorded AbsRel change within :data:`MAX_ABSREL_CHANGE`). A path asked for explicitly
that cannot be had raises :class:`PathUnavailable`: nothing falls back silently.
"""

import json
from dataclasses import dataclass
from functools import cache

import numpy as np
import onnx
import onnxruntime as ort

from mvs2d_contract import openvino_runtime
from mvs2d_contract.errors import ContractError
from mvs2d_contract.onnx_io import ModelMetadata, split_graph

PROVIDERS: tuple[str, ...] = ("cpu", "openvino")
PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "int8")
REDUCED_PRECISIONS: tuple[str, ...] = ("bf16", "int8")
MAX_ABSREL_CHANGE = 0.01
"""``auto`` takes a reduced precision only where |AbsRel change| vs fp32 was at most this."""
OPENVINO_EP = "OpenVINOExecutionProvider"
OPENVINO_HINTS = {"fp32": "f32", "bf16": "bf16", "int8": "f32"}
"""OpenVINO ``INFERENCE_PRECISION_HINT`` per precision (int8 layers stay int8 under f32)."""
OPENVINO_RUNTIME_CONFIG = "mvs2d.openvino_runtime_config"
"""The session-options entry that carries OpenVINO's properties (JSON) to OpenVINO's runtime."""


class PathUnavailable(ContractError):
    """An execution path asked for that this machine or this model cannot run."""


@dataclass(frozen=True)
class ExecutionPath:
    """One provider and precision."""

    provider: str
    precision: str

    def __str__(self) -> str:
        return f"{self.provider}/{self.precision}"


@dataclass(frozen=True)
class PathChoice:
    """The path chosen for a model, and why (logged and reported by the service)."""

    path: ExecutionPath
    reason: str
    validation: dict | None
    """The model's recorded validation of this path (None: fp32, or not measured)."""


@dataclass(frozen=True)
class OpenVINOBackend:
    """What runs the ``openvino`` provider on this machine."""

    name: str
    """``onnxruntime-ep-openvino`` (the plugin, where it offers this CPU) or ``openvino``
    (OpenVINO's own runtime, :mod:`mvs2d_contract.openvino_runtime`, where it does not)."""
    capabilities: tuple[str, ...]
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU (``BF16`` where it is native)."""
    device: ort.OrtEpDevice | None
    """The plugin's CPU device; None for OpenVINO's runtime."""
    note: str
    """Why this backend (empty for the plugin)."""


def _plugin_device() -> tuple[ort.OrtEpDevice | None, str]:
    """(the OpenVINO plugin's CPU device, registered in this process, or None; why not)."""
    try:
        import onnxruntime_ep_openvino
    except ImportError:
        return None, (
            "the OpenVINO execution provider is not installed "
            "(pip install onnxruntime-ep-openvino; it is part of the serve extra on x86-64)"
        )
    try:
        ort.register_execution_provider_library(
            OPENVINO_EP, onnxruntime_ep_openvino.get_library_path()
        )
    except Exception as err:  # a plugin built for another onnxruntime or platform
        return None, f"the OpenVINO execution provider does not load: {err}"
    devices = ort.get_ep_devices()
    for device in devices:
        if device.ep_name == OPENVINO_EP and device.ep_metadata.get("ov_device") == "CPU":
            return device, ""
    vendors = sorted({d.device.vendor for d in devices if d.ep_name == "CPUExecutionProvider"})
    if vendors and not any("intel" in vendor.lower() for vendor in vendors):
        return None, (
            f"the OpenVINO execution provider offers no device for this CPU (vendor "
            f"{', '.join(vendors)}): the plugin offers Intel CPUs only"
        )
    return None, "the OpenVINO execution provider offers no CPU device"


@cache
def openvino_backend() -> tuple[OpenVINOBackend | None, str]:
    """(what runs the ``openvino`` provider here, or None; why not): the onnxruntime plugin
    where it offers this CPU, else OpenVINO's own runtime (the same OpenVINO build)."""
    device, plugin_reason = _plugin_device()
    if device is not None:
        found = device.ep_metadata.get("OPTIMIZATION_CAPABILITIES", "").split()
        return OpenVINOBackend("onnxruntime-ep-openvino", tuple(found), device, ""), ""
    core, runtime_reason = openvino_runtime.cpu_core()
    if core is not None:
        note = f"openvino runs on OpenVINO's own runtime: {plugin_reason}"
        found = openvino_runtime.capabilities(core)
        return OpenVINOBackend("openvino", tuple(found), None, note), ""
    return None, f"{plugin_reason}; {runtime_reason}"


def openvino_has_bf16() -> bool:
    """Whether OpenVINO reports native bf16 on this CPU (``OPTIMIZATION_CAPABILITIES``)."""
    backend = openvino_backend()[0]
    return backend is not None and "BF16" in backend.capabilities


def unavailable_reason(path: ExecutionPath, metadata: ModelMetadata) -> str | None:
    """Why ``path`` cannot run ``metadata``'s model here, or None where it can."""
    if path.provider not in PROVIDERS:
        return f"provider {path.provider!r} is not one of {list(PROVIDERS)}"
    if path.precision not in PRECISIONS:
        return f"precision {path.precision!r} is not one of {list(PRECISIONS)}"
    int8_file = metadata.quantization == "int8"
    if int8_file != (path.precision == "int8"):
        held = "an int8 (QDQ) model" if int8_file else "a float model"
        return f"the model file is {held}; precision {path.precision} needs the other kind"
    if path.provider == "openvino" and openvino_backend()[0] is None:
        return openvino_backend()[1]
    if path.precision == "bf16" and path.provider != "openvino":
        return "bf16 runs on the openvino provider only"
    if path.precision == "bf16" and not openvino_has_bf16():
        return "this CPU has no native bf16 (neither AMX nor AVX512-BF16, as OpenVINO reports)"
    return None


def recorded_validation(path: ExecutionPath, metadata: ModelMetadata) -> dict | None:
    """The model's validation record of ``path``, or None."""
    return metadata.validation.get(str(path))


def is_validated(path: ExecutionPath, metadata: ModelMetadata) -> bool:
    """fp32, or a reduced precision whose recorded AbsRel change is within the bound."""
    if path.precision not in REDUCED_PRECISIONS:
        return True
    record = recorded_validation(path, metadata)
    return record is not None and abs(record["absrel_change"]) <= MAX_ABSREL_CHANGE


def choose_path(metadata: ModelMetadata, provider: str, precision: str) -> PathChoice:
    """Resolve ``provider`` (auto|cpu|openvino) and ``precision`` (auto|fp32|bf16|int8).

    Explicit values are honoured or refused (:class:`PathUnavailable`); ``auto`` takes the first
    path, fastest first, that runs here and is validated for this model.
    """
    providers = PROVIDERS[::-1] if provider == "auto" else (provider,)  # openvino first
    if precision != "auto":
        precisions: tuple[str, ...] = (precision,)
    else:
        precisions = ("int8",) if metadata.quantization == "int8" else ("bf16", "fp32")
    refused = []
    for name in precisions:
        for provider_name in providers:
            path = ExecutionPath(provider_name, name)
            reason = unavailable_reason(path, metadata)
            if reason is None and precision == "auto" and not is_validated(path, metadata):
                reason = _unvalidated_reason(path, metadata)
            if reason is None:
                notes = [f"asked {provider}/{precision}", *refused]
                if path.provider == "openvino" and openvino_backend()[0].note:
                    notes.append(openvino_backend()[0].note)
                if not is_validated(path, metadata):
                    notes.append(
                        f"{path} is served as asked: {_unvalidated_reason(path, metadata)}"
                    )
                return PathChoice(path, "; ".join(notes), recorded_validation(path, metadata))
            refused.append(f"{path}: {reason}")
    hint = " (name the precision to serve an unvalidated path)" if precision == "auto" else ""
    raise PathUnavailable(
        f"no execution path for {provider}/{precision}: " + "; ".join(refused) + hint
    )


def _unvalidated_reason(path: ExecutionPath, metadata: ModelMetadata) -> str:
    record = recorded_validation(path, metadata)
    if record is None:
        return "not validated for this model (no record in its metadata)"
    return f"recorded AbsRel change {record['absrel_change']:+.2%} exceeds {MAX_ABSREL_CHANGE:.0%}"


def session_options(
    path: ExecutionPath, threads: int, cache_dir: str | None = None
) -> ort.SessionOptions:
    """onnxruntime session options that run ``path`` with ``threads`` intra-op threads, and only
    ``path``: for OpenVINO's plugin, CPU fallback of any node is an error, not a silent
    placement. Where OpenVINO's own runtime runs the provider, the options carry its properties
    (:data:`OPENVINO_RUNTIME_CONFIG`) for :func:`create_session`.

    ``cache_dir``: OpenVINO's compiled-model cache (a restart then skips compilation).

    Raises :class:`PathUnavailable` where the provider cannot run here (onnxruntime would crash
    on a missing device).
    """
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    if path.provider == "openvino":
        backend, reason = openvino_backend()
        if backend is None:
            raise PathUnavailable(f"{path} cannot run here: {reason}")
        config = {
            "INFERENCE_PRECISION_HINT": OPENVINO_HINTS[path.precision],
            "INFERENCE_NUM_THREADS": threads,
            "PERFORMANCE_HINT": "LATENCY",
        }
        if cache_dir:
            config["CACHE_DIR"] = cache_dir
        if backend.device is None:
            options.add_session_config_entry(OPENVINO_RUNTIME_CONFIG, json.dumps(config))
        else:
            options.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
            options.add_provider_for_devices(
                [backend.device], {"load_config": json.dumps({"CPU": config})}
            )
    return options


def _openvino_runtime_config(options: ort.SessionOptions) -> dict | None:
    """The OpenVINO properties :func:`session_options` left for OpenVINO's runtime, or None."""
    try:
        return json.loads(options.get_session_config_entry(OPENVINO_RUNTIME_CONFIG))
    except RuntimeError:  # onnxruntime's answer for an absent entry
        return None


Session = ort.InferenceSession | openvino_runtime.OpenVINOSession
"""What :func:`create_session` makes; both run as ``session.run(outputs, feed)``."""


def create_session(model: str | bytes, path: ExecutionPath, options: ort.SessionOptions) -> Session:
    """A session for ``model`` (a file name, or a serialised graph) on ``path`` (``options``
    from :func:`session_options`, further tuned by the caller); raises :class:`PathUnavailable`
    where onnxruntime placed it elsewhere or OpenVINO does not compile it."""
    if path.provider == "cpu":
        session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    elif (config := _openvino_runtime_config(options)) is not None:
        try:
            return openvino_runtime.OpenVINOSession(model, config)
        except RuntimeError as err:
            raise PathUnavailable(f"OpenVINO does not compile the model for {path}: {err}") from err
    else:
        session = ort.InferenceSession(model, options)
    expected = OPENVINO_EP if path.provider == "openvino" else "CPUExecutionProvider"
    if session.get_providers()[0] != expected:
        raise PathUnavailable(f"onnxruntime runs {session.get_providers()}, not {expected}")
    return session


@dataclass(frozen=True)
class ModelSessions:
    """How a model runs: for a multi-view model, its graph split at the reference keys
    (``onnx_io.split_graph``) with one session per part; for ``mono``, the whole graph."""

    head: Session
    keys: Session | None
    """None for a model without references (``mono``)."""
    key_names: tuple[str, ...] = ()
    """The keys part's outputs, ``reference_keys_<stage>``."""

    def reference_keys(self, references: np.ndarray) -> dict[str, np.ndarray]:
        """``references`` [B, N, 3, H, W] float32 -> ``reference_keys_<stage>`` [B, N, c, h, w]."""
        if self.keys is None:
            return {}
        names = list(self.key_names)
        return dict(zip(names, self.keys.run(names, {"references": references}), strict=True))

    def run(self, outputs: list[str], feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The whole graph's ``outputs`` (maps or matching logits) from its ``feed``
        (``onnx_io.graph_feed``): the references' keys, then the head."""
        head = {name: value for name, value in feed.items() if name != "references"}
        if "references" in feed:
            head |= self.reference_keys(feed["references"])
        return self.head.run(outputs, head)


def create_sessions(
    model: onnx.ModelProto,
    metadata: ModelMetadata,
    path: ExecutionPath,
    options: ort.SessionOptions,
) -> ModelSessions:
    """The sessions that run ``model`` on ``path`` (see :func:`create_session`)."""
    if not metadata.attention_layers:
        return ModelSessions(create_session(model.SerializeToString(), path, options), None)
    split = split_graph(model, metadata)
    return ModelSessions(
        head=create_session(split.head.SerializeToString(), path, options),
        keys=create_session(split.keys.SerializeToString(), path, options),
        key_names=tuple(output.name for output in split.keys.graph.output),
    )
