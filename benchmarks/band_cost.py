"""What a band across the epipolar line costs: the bundled model against its own weights laid
out as ``scannet_robust_band`` (layer2 samples each hypothesis at 3 points), side by side.

    python benchmarks/band_cost.py [--repeats 5]

The band model is exported here from the bundled checkpoint (same tensors; its band is untrained,
so only its speed means anything). For each float path this machine has, both engines answer the
same 640x480 request (``DepthEngine.estimate``: resizing, float64 grids, inference) at the bundled
model's default working resolution and at 480x640, with 2 and 6 references, one after the other;
the ratio is band seconds / line seconds in this run. Not part of CI (minutes).
"""

import argparse
import gc
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path[:0] = [str(ROOT.parent), str(ROOT)]

from execution_paths import CHECKPOINT, FLOAT_PATHS, REFERENCES, cpu_line, median_estimates  # noqa: E402

from model_export.checkpoint import load_shared_tensors  # noqa: E402
from model_export.config import get_config  # noqa: E402
from model_export.export import export_onnx, model_metadata  # noqa: E402
from model_export.mvs2d import MVS2D  # noqa: E402
from model_export.validation import HIGH_RESOLUTION  # noqa: E402
from model_export.working_resolution import latency_request  # noqa: E402
from mvs2d_contract.onnx_io import read_metadata  # noqa: E402
from mvs2d_contract.runtime import ExecutionPath, unavailable_reason  # noqa: E402
from service.engine import DepthEngine, EngineOptions  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402


def export_band_model(out: Path) -> None:
    """The bundled checkpoint's tensors in the ``scannet_robust_band`` layout, exported to ``out``."""
    model = MVS2D(get_config("scannet_robust_band"))
    missing = load_shared_tensors(model, CHECKPOINT)
    assert not missing, missing
    export_onnx(
        model.eval(),
        out,
        model_metadata(model, "timing only", "bundled, band untrained"),
        fp16_weights=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(cpu_line())
    sizes = sorted({read_metadata(BUNDLED_MODEL).default_resolution, HIGH_RESOLUTION})
    print("\n## a 640x480 request, 2 threads, median seconds (grids: their float64 building, ms)")
    print(
        "| path | working size | refs | line s | band s | band / line | line grids | band grids |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as folder:
        band_model = Path(folder) / "band.onnx"
        export_band_model(band_model)
        for name in FLOAT_PATHS:
            path = ExecutionPath(*name.split("/"))
            reason = unavailable_reason(path, read_metadata(BUNDLED_MODEL))
            if reason:
                print(f"| {name} | skipped: {reason} | | | | | | |")
                continue
            options = EngineOptions(
                provider=path.provider, precision=path.precision, reference_cache_mb=0
            )
            engines = [DepthEngine(m, options) for m in (BUNDLED_MODEL, band_model)]
            for size in sizes:
                for refs in REFERENCES:
                    query = replace(latency_request(refs), working_resolution=size)
                    (line, line_grids), (band, band_grids) = median_estimates(
                        [(engine, query) for engine in engines], args.repeats
                    )
                    print(
                        f"| {name} | {size[0]}x{size[1]} | {refs} | {line:.3f} | {band:.3f} "
                        f"| {band / line:.2f} | {line_grids * 1000:.1f} | {band_grids * 1000:.1f} |"
                    )
            del engines
            gc.collect()


if __name__ == "__main__":
    main()
