"""Fusion evaluation: raw back-projection, consistency fusion and the TSDF mesh against known
geometry, on rendered scan sequences and on the real ScanNet frames; and fusion's memory over
a long sequence.

    python benchmarks/fusion.py [--frames 20] [--seeds 7007,7008] [--size 480x640]
        [--model M.onnx] [--working-resolution HxW] [--parts rendered,real,memory]

Each rendered sequence (``model_export.data.sequences``: a camera panning along a room) is
scanned by ``mvs2d-client scan`` against a live server on the bundled model (at its default
working resolution, or ``--working-resolution``), then:
- raw: every pixel of every frame back-projected, the pixels whose confidence passes each of
  :data:`RAW_CONFIDENCES` (the model's own filter, to set fusion against at equal completeness),
  and every pixel after the photometric refinement that ``--fuse`` runs first;
- fusion: ``mvs2d-client scan --fuse`` with its defaults and a few other thresholds, refined
  first (the default) and not (``--no-fuse-refine``);
- TSDF: the mesh's vertices (``--mesh`` defaults) from the fusion-filtered depth.
Clouds are thinned to one point per 1 cm voxel, as is the ground truth (every frame's true depth
back-projected). Accuracy: share of predicted points within 5/10 cm of the truth; completeness:
share of true points within 5/10 cm of a prediction; F-score at 5 cm; median distance.
Real frames (``$MVS2D_SHARED``, three ScanNet views): the issue's measure, points projected into
frame 000002 where its ground truth is valid, median distance to that frame's true surface and
its true points covered within 10 cm. Memory: the peak that fusing 50, 100 and 200 frames
allocates (tracemalloc), in a child process each. Prints the CPU first; times are noisy on a shared machine.
"""

import argparse
import contextlib
import io
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "clients" / "python")]

from live_server import running_server  # noqa: E402

from model_export.data.sequences import render_sequence  # noqa: E402
from model_export.data.synthetic import TEST_SEED_BASE  # noqa: E402
from model_export.validation import cpu_model  # noqa: E402
from mvs2d_client import data  # noqa: E402
from mvs2d_client.camera import back_project, project, to_camera, to_world  # noqa: E402
from mvs2d_client.cli import main as client_main  # noqa: E402
from mvs2d_client.fusion import FrameMaps, FusionFrame, fuse, refined_depths  # noqa: E402
from service.settings import BUNDLED_MODEL  # noqa: E402

SHARED = Path(os.environ.get("MVS2D_SHARED", ROOT.parent / "shared"))
VOXEL_M = 0.01
SETTINGS = (  # (k neighbours that must agree, relative depth error, pixel error, refined first)
    (1, 0.10, 4, True),
    (0, 0.10, 4, True),
    (1, 0.30, 8, True),
    (2, 0.05, 2, True),
    (1, 0.10, 4, False),
    (1, 0.02, 1, False),
)
RAW_CONFIDENCES = (0.1, 0.2)
"""Confidence thresholds of the filtered raw rows."""
VARIANTS = {
    f"fusion k={k} {100 * depth:g}% {pixels}px" + ("" if refined else ", not refined"): [
        *("--fuse-agree", str(k), "--fuse-depth-error", str(depth)),
        *("--fuse-pixel-error", str(pixels)),
        *(() if refined else ("--no-fuse-refine",)),
    ]
    for k, depth, pixels, refined in SETTINGS
}


def refined_scan_depths(
    folder: Path, names: list[str], k: np.ndarray, poses: list[np.ndarray], depths: list
) -> list[np.ndarray]:
    """Each frame's depth refined photometrically as ``--fuse`` refines it before its check
    (``mvs2d_client.fusion.refined_depths``: the same neighbours, the frames' images)."""
    frames = [
        FusionFrame(
            name,
            k,
            pose,
            lambda d=depth, name=name: FrameMaps(
                d, np.ones_like(d), data.read_rgb(folder / "rgb" / f"{name}.jpg")
            ),
        )
        for name, pose, depth in zip(names, poses, depths, strict=True)
    ]
    return list(refined_depths(frames))


def thin(points: np.ndarray) -> np.ndarray:
    """One point (the first) per :data:`VOXEL_M` voxel."""
    if not len(points):
        return points
    _, first = np.unique(np.floor(points / VOXEL_M).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def scores(predicted: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Accuracy/completeness at 5 and 10 cm, F-score at 5 cm, median distance (m), points."""
    predicted, truth = thin(predicted), thin(truth)
    if not len(predicted):
        return {"points": 0}
    to_truth, _ = cKDTree(truth).query(predicted)
    to_prediction, _ = cKDTree(predicted).query(truth)
    result = {"points": len(predicted), "median_m": float(np.median(to_truth))}
    for cm in (5, 10):
        result[f"acc@{cm}cm"] = float(np.mean(to_truth < cm / 100))
        result[f"comp@{cm}cm"] = float(np.mean(to_prediction < cm / 100))
    a, c = result["acc@5cm"], result["comp@5cm"]
    result["F@5cm"] = 2 * a * c / (a + c) if a + c else 0.0
    return result


def world_points(depth: np.ndarray, k: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
    """Back-projection [M, 3] of the pixels with depth > 0 (world frame)."""
    v, u = np.nonzero(np.nan_to_num(depth) > 0)
    return to_world(world_to_camera, back_project(k, u, v, depth[v, u]))


def cloud(depths: list[np.ndarray], k: np.ndarray, world_to_camera: list[np.ndarray]) -> np.ndarray:
    """Every frame's :func:`world_points`, one cloud [M, 3]."""
    return np.concatenate(
        [world_points(d, k, pose) for d, pose in zip(depths, world_to_camera, strict=True)]
    )


def read_ply_points(path: Path) -> np.ndarray:
    """xyz [M, 3] of a binary little-endian PLY with float x, y, z first (ours or Open3D's)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode()
    count = int(re.search(r"element vertex (\d+)", header)[1])
    vertex_part = header.split("element vertex")[1].split("element")[0]
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "int": "<i4"}
    fields = [
        (name, types[kind]) for kind, name in re.findall(r"property (\w+) (\w+)", vertex_part)
    ]
    vertices = np.frombuffer(raw[end:], np.dtype(fields), count=count)
    return np.stack([vertices["x"], vertices["y"], vertices["z"]], 1).astype(np.float64)


def write_folder(root: Path, sequence: dict) -> None:
    """A ScanNet-style folder (camera-to-world poses) of a rendered sequence."""
    for sub in ("rgb", "depth", "pose"):
        (root / sub).mkdir(parents=True)
    np.savetxt(root / "intrinsics.txt", sequence["intrinsics"])
    for i, (image, depth, pose) in enumerate(
        zip(sequence["images"], sequence["depths"], sequence["world_to_camera"], strict=True)
    ):
        cv2.imwrite(
            str(root / "rgb" / f"{i:06d}.jpg"), image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90]
        )
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.round(depth * 1000).astype(np.uint16))
        np.savetxt(root / "pose" / f"{i:06d}.txt", np.linalg.inv(pose))


def run_client(args: list[str]) -> tuple[str, float]:
    """``mvs2d-client ARGS`` in process: its stdout and seconds (frames that fail, such as a
    frame with no reference, are printed and left out)."""
    out, err = io.StringIO(), io.StringIO()
    started = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = client_main(args)
    for line in re.findall(r"^  failed .*$", out.getvalue(), re.MULTILINE):
        print(f"  ({line.strip()})")
    if code not in (0, 1) or "frames written" not in out.getvalue():
        raise RuntimeError(
            f"mvs2d-client {' '.join(args)} exited {code}: {out.getvalue()}{err.getvalue()}"
        )
    return out.getvalue(), time.perf_counter() - started


def methods(
    server: list[str],
    folder: Path,
    out: Path,
    frames: list[str],
    k: np.ndarray,
    poses,
    convention: str,
) -> dict:
    """Each method's world points [M, 3] and seconds, after scanning ``folder`` (poses in
    ``convention``; ``poses`` world-to-camera) into ``out``; ``server``: the client's options
    before ``scan`` and the request's after it (:func:`client_options`)."""
    scan = [*server, str(folder), "--out", str(out), "--pose-convention", convention]
    printed, scan_seconds = run_client(scan)
    started = time.perf_counter()
    done = [
        (name, pose)
        for name, pose in zip(frames, poses, strict=True)
        if (out / f"{name}_depth.npy").is_file()
    ]
    poses_done = [pose for _, pose in done]
    depths = [np.load(out / f"{name}_depth.npy") for name, _ in done]
    confidences = [np.load(out / f"{name}_confidence.npy") for name, _ in done]
    found = {"raw back-projection": (cloud(depths, k, poses_done), time.perf_counter() - started)}
    for threshold in RAW_CONFIDENCES:
        kept = [np.where(c >= threshold, d, 0) for d, c in zip(depths, confidences, strict=True)]
        found[f"raw, confidence >= {threshold:g}"] = (cloud(kept, k, poses_done), 0.0)
    started = time.perf_counter()
    refined = refined_scan_depths(folder, [name for name, _ in done], k, poses_done, depths)
    found["raw, refined photometrically"] = (
        cloud(refined, k, poses_done),
        time.perf_counter() - started,
    )
    for name, options in VARIANTS.items():
        _, seconds = run_client([*scan, "--fuse", *options])
        found[name] = (read_ply_points(out / "fused.ply"), seconds)
    _, seconds = run_client([*scan, "--mesh"])
    found["TSDF mesh (--mesh defaults)"] = (read_ply_points(out / "mesh.ply"), seconds)
    resolution = re.search(r"working resolution [^\n]*", printed)
    print(f"  scan: {scan_seconds:.1f} s for {len(frames)} frames, {resolution.group(0)}")
    return found


def client_options(url: str, working_resolution: str | None) -> list[str]:
    """``mvs2d-client --server URL scan`` with ``--working-resolution`` where given."""
    request = ["--working-resolution", working_resolution] if working_resolution else []
    return ["--server", url, "scan", *request]


def print_table(rows: list[tuple[str, dict, float]]) -> None:
    keys = ["acc@5cm", "comp@5cm", "F@5cm", "acc@10cm", "comp@10cm", "median_m"]
    print(f"  {'method':24} " + " ".join(f"{k:>9}" for k in keys) + f" {'points':>8} {'s':>6}")
    for name, score, seconds in rows:
        values = " ".join(f"{score.get(k, float('nan')):9.3f}" for k in keys)
        print(f"  {name:24} {values} {score['points']:8d} {seconds:6.1f}")


def rendered(
    server: list[str], seeds: list[int], frames: int, size: tuple[int, int], work: Path
) -> dict:
    results = {}
    for seed in seeds:
        sequence = render_sequence(TEST_SEED_BASE + seed, frames, size)
        folder, out = work / f"seq{seed}", work / f"seq{seed}-out"
        write_folder(folder, sequence)
        k, poses = sequence["intrinsics"], sequence["world_to_camera"]
        truth = cloud(list(sequence["depths"]), k, list(poses))
        names = [f"{i:06d}" for i in range(frames)]
        median = np.median(sequence["depths"][sequence["depths"] > 0])
        print(f"sequence {seed}: {frames} frames {size[1]}x{size[0]}, median depth {median:.2f} m")
        rows = [
            (name, scores(points, truth), seconds)
            for name, (points, seconds) in methods(
                server, folder, out, names, k, poses, "camera_to_world"
            ).items()
        ]
        print_table(rows)
        results[seed] = {name: score for name, score, _ in rows}
    return results


def real_frames(server: list[str], work: Path) -> dict | None:
    """The issue's measure on the three real frames: seen by 000002 where its truth is valid."""
    folder = SHARED / "fixtures" / "scannet_scene0708_00"
    if not folder.is_dir():
        print(f"real frames: skipped ({folder} is absent)")
        return None
    k = np.loadtxt(folder / "intrinsics.txt")[:3, :3]
    names = sorted(p.stem for p in (folder / "rgb").glob("*.jpg"))
    poses = [np.loadtxt(folder / "pose" / f"{n}.txt") for n in names]  # world-to-camera files
    truth_depth = cv2.imread(str(folder / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    source = poses[names.index("000002")]
    truth = world_points(truth_depth, k, source)
    found = methods(server, folder, work / "real-out", names, k, poses, "world_to_camera")
    own = np.load(work / "real-out" / "000002_depth.npy")
    found["raw, frame 000002 alone"] = (world_points(own, k, source), 0.0)
    print("real frames (ScanNet scene0708_00; points seen by 000002 where its truth is valid)")
    print(f"  {'method':28} {'median_cm':>9} {'covered@10cm':>12} {'points':>8}")
    results = {}
    height, width = truth_depth.shape
    truth_tree = cKDTree(truth)
    for name, (points, _) in found.items():
        x, y, z = project(k, to_camera(source, points))
        u, v = np.round(x).astype(int), np.round(y).astype(int)
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = points[inside][truth_depth[v[inside], u[inside]] > 0]
        distance, _ = truth_tree.query(seen)
        covered = np.mean(cKDTree(seen).query(truth)[0] < 0.10) if len(seen) else 0.0
        results[name] = {
            "median_m": float(np.median(distance)),
            "covered@10cm": float(covered),
            "points": len(seen),
        }
        print(f"  {name:28} {100 * np.median(distance):9.2f} {covered:12.3f} {len(seen):8d}")
    return results


def memory_child(frames: int) -> None:
    """Fuse ``frames`` frames (a rendered 20-frame sequence's true depth with 1% noise and its
    images, cycled along a line so that every frame has neighbours; refined first, as by
    default) and print the peak allocated and the peak RSS (MiB)."""
    sequence = render_sequence(TEST_SEED_BASE + 7008, 20, (480, 640))
    k, base = sequence["intrinsics"], sequence["world_to_camera"]
    rng = np.random.default_rng(0)
    inputs = []
    for i in range(frames):
        pose = base[i % 20].copy()
        depth, image = sequence["depths"][i % 20], sequence["images"][i % 20]

        def maps(d: np.ndarray = depth, c: np.ndarray = image) -> FrameMaps:
            return FrameMaps(d * rng.normal(1, 0.01, d.shape), np.ones_like(d), c)

        inputs.append(FusionFrame(f"{i:06d}", k, pose, maps))
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    with tempfile.TemporaryDirectory() as out:
        report = fuse(inputs, Path(out) / "fused.ply")
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"frames": frames, "points": report.points, "peak_mib": peak, "rss_mib": rss}))


def memory() -> list[dict]:
    rows = []
    for frames in (50, 100, 200):
        done = subprocess.run(
            [sys.executable, __file__, "--memory-child", str(frames)],
            capture_output=True,
            text=True,
            check=True,
        )
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        row = rows[-1]
        print(
            f"  {frames:4d} frames: {row['points']:9d} points, peak allocated while fusing "
            f"{row['peak_mib']:.0f} MiB (process peak RSS, with the rendering: {row['rss_mib']:.0f})"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--seeds", default="7007,7008", help="test-split room seeds (offsets)")
    parser.add_argument("--size", default="480x640")
    parser.add_argument("--json", type=Path, help="write the numbers here")
    parser.add_argument("--model", type=Path, default=BUNDLED_MODEL, help="the served model")
    parser.add_argument(
        "--working-resolution", metavar="HxW", help="asked of every request (default: the model's)"
    )
    parser.add_argument(
        "--parts", default="rendered,real,memory", help="which of rendered, real, memory to run"
    )
    parser.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_child:
        return memory_child(args.memory_child)
    parts = set(args.parts.split(","))
    if parts - {"rendered", "real", "memory"}:
        parser.error(f"--parts: unknown {sorted(parts - {'rendered', 'real', 'memory'})}")
    print(f"CPU: {cpu_model()}; model {args.model.name}")
    size = tuple(int(v) for v in args.size.split("x"))
    results = {}
    if args.working_resolution:
        results["working_resolution"] = args.working_resolution
    with tempfile.TemporaryDirectory() as work, running_server(args.model) as (url, _):
        server = client_options(url, args.working_resolution)
        if "rendered" in parts:
            seeds = [int(s) for s in args.seeds.split(",") if s]
            results["rendered"] = rendered(server, seeds, args.frames, size, Path(work))
        if "real" in parts:
            results["real"] = real_frames(server, Path(work))
    if "memory" in parts:
        print("memory (fusion alone, child processes)")
        results["memory"] = memory()
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
