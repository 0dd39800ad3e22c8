"""OpenVINO's own runtime (the ``openvino`` package) as the ``openvino`` provider's second
backend, for CPUs the onnxruntime plugin does not offer.

The plugin (``onnxruntime-ep-openvino`` 1.8.1) offers a device only where the CPU's vendor is
Intel; on an AMD EPYC it registers and offers nothing. OpenVINO's CPU plugin itself runs on any
x86-64 CPU, so there the same OpenVINO build (2026.4.1, the one the plugin bundles) compiles the
ONNX graph directly. Same precision hints, same kernels; a compiled model runs the whole graph or
fails to compile, so there is no partial placement to guard against.
"""

import threading
from functools import cache

import numpy as np


@cache
def cpu_core() -> tuple[object | None, str]:
    """(an ``openvino.Core`` whose devices include the CPU, or None; why not)."""
    try:
        import openvino
    except ImportError:
        return None, (
            "OpenVINO's runtime is not installed (pip install openvino==2026.4.1; it is part of "
            "the serve extra on x86-64)"
        )
    core = openvino.Core()
    if "CPU" not in core.available_devices:
        return None, f"OpenVINO's runtime offers no CPU device (it has {core.available_devices})"
    return core, ""


def capabilities(core: object) -> list[str]:
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU (``BF16`` where it is native)."""
    return list(core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


class OpenVINOSession:
    """One compiled model, run like an onnxruntime session: ``run(outputs, feed)``.

    One infer request, taken under a lock: calls from several threads run one at a time (an
    infer request is not thread-safe; they would share the same cores anyway).
    """

    def __init__(self, model: str | bytes, config: dict[str, str | int]) -> None:
        """``model``: an ONNX file name or serialised graph; ``config``: OpenVINO CPU properties
        (``INFERENCE_PRECISION_HINT``, ``INFERENCE_NUM_THREADS``, ``CACHE_DIR``, ...)."""
        core, reason = cpu_core()
        if core is None:
            raise RuntimeError(reason)
        self._compiled = core.compile_model(core.read_model(model), "CPU", config)
        self._request = self._compiled.create_infer_request()
        self._lock = threading.Lock()

    def run(self, outputs: list[str], feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """``outputs`` by name, as arrays of their own (the request's buffers are reused)."""
        with self._lock:
            result = self._request.infer(feed, share_inputs=True, share_outputs=False)
            return [np.asarray(result[name]) for name in outputs]
