"""``mvs2d-batch`` in local Ray mode on a small folder: the same files as the HTTP scan, frame
by frame, and a second run skips what is done."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from live_server import running_server

from mvs2d_client.cli import main as client_main
from mvs2d_client.scene import reference_windows
from service.engine import DepthEngine, EngineOptions

from fixtures import EXAMPLE

FRAMES = ("000000", "000001", "000002")


def small_folder(root: Path) -> Path:
    """The sample scene's first three frames at 160x120, camera-to-world poses."""
    for sub in ("rgb", "pose"):
        (root / sub).mkdir(parents=True)
    for stem in FRAMES:
        image = cv2.imread(str(EXAMPLE / "rgb" / f"{stem}.jpg"))
        cv2.imwrite(
            str(root / "rgb" / f"{stem}.jpg"),
            cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA),
        )
        (root / "pose" / f"{stem}.txt").write_text((EXAMPLE / "pose" / f"{stem}.txt").read_text())
    np.savetxt(
        root / "intrinsics.txt", np.loadtxt(EXAMPLE / "intrinsics.txt") * [[0.25], [0.25], [1]]
    )
    return root


def batch(folder: Path, out: Path, model: Path, *options: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "mvs2d_batch.cli", str(folder), "--out", str(out), *options]
    command += ["--pose-convention", "camera_to_world", "--model", str(model)]
    command += ["--provider", "cpu", "--precision", "fp32", "--threads", "2"]
    return subprocess.run(command, capture_output=True, text=True, timeout=600)


def test_batch_writes_what_the_scan_writes(tmp_path: Path, exported_models) -> None:
    model = exported_models("scannet")
    folder = small_folder(tmp_path / "room")
    with running_server(model, provider="cpu", precision="fp32") as (url, _):
        scan = ["--server", url, "scan", str(folder), "--out", str(tmp_path / "http")]
        assert client_main([*scan, "--pose-convention", "camera_to_world"]) == 0
    done = batch(folder, tmp_path / "batch", model)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    assert "3 frames written, 0 already done, 0 failed" in done.stdout
    assert "Ray: " in done.stdout and "s to start" in done.stdout
    for stem in FRAMES:
        for suffix in ("_depth.npy", "_confidence.npy"):
            http, ray = (np.load(tmp_path / side / f"{stem}{suffix}") for side in ("http", "batch"))
            np.testing.assert_allclose(ray, http, atol=1e-5, err_msg=stem + suffix)
        for suffix in ("_depth.png", "_preview.png", ".ply"):
            assert (tmp_path / "batch" / f"{stem}{suffix}").is_file(), stem + suffix
    again = batch(folder, tmp_path / "batch", model)
    assert again.returncode == 0 and "0 frames written, 3 already done, 0 failed" in again.stdout
    assert "Ray: " not in again.stdout  # nothing to do: Ray is not started
    assert "warning" not in again.stderr
    records = [
        json.loads((tmp_path / side / "scan.json").read_text()) for side in ("http", "batch")
    ]
    assert records[0] == records[1] and records[1]["working_resolution"] == "the model's"
    other = batch(folder, tmp_path / "batch", model, "--working-resolution", "64x96")
    assert other.returncode == 0 and "3 already done" in other.stdout
    assert (
        "mvs2d-batch: warning: the 3 frames already done in " in other.stderr
        and 'working_resolution: "the model\'s" before, [64, 96] now' in other.stderr
    )


def test_batch_refuses_what_does_not_fit(tmp_path: Path, exported_models) -> None:
    folder = small_folder(tmp_path / "room")
    command = [sys.executable, "-m", "mvs2d_batch.cli", str(folder), "--out", str(tmp_path / "o")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "give --pose-convention" in done.stderr
    command += ["--pose-convention", "camera_to_world", "--working-resolution", "100x128"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "working_resolution: height 100 must be a multiple of 32" in done.stderr


def test_the_plan_names_frames_given_fewer_references(tmp_path: Path) -> None:
    """Three frames give each at most two references: asked for three, the plan says so per
    folder (the CLI prints its warnings before Ray starts); asked for two, it says nothing."""
    from mvs2d_batch.plan import plan

    folder = small_folder(tmp_path / "room")
    short = plan([folder], tmp_path / "out", "camera_to_world", None, None, 3)
    assert [len(json.loads(row["views"])["images"]) for row in short.rows] == [3, 3, 3]
    assert short.warnings == [
        "room: 3 of 3 frames got fewer than the 3 references asked: 000000 (2), 000001 (2), "
        f"000002 (2) (a reference needs {reference_windows()} to its frame)"
    ]
    assert plan([folder], tmp_path / "out", "camera_to_world", None, None, 2).warnings == []


def test_the_actor_asks_what_the_options_say(tmp_path: Path, exported_models) -> None:
    """--working-resolution and --refine-rotations reach every frame's query: the actor's depth
    is the engine's for the same request, not the default one's, and the frame's
    ``_refinement.json`` holds the engine's corrections and factor."""
    from mvs2d_batch.plan import plan
    from mvs2d_batch.run import DepthActor, RequestOptions, read_frame

    model = str(exported_models("scannet"))
    options = RequestOptions((64, 96), refine_rotations=True)
    actor = DepthActor(model, 2, "cpu", "fp32", 0.0, options)
    rows = plan(
        [small_folder(tmp_path / "room")], tmp_path / "out", "camera_to_world", None, None, 2
    ).rows
    answer = actor({key: np.array([rows[0][key]], dtype=object) for key in rows[0]})
    assert answer["error"] == [""]
    written = np.load(tmp_path / "out" / f"{FRAMES[0]}_depth.npy")
    job = read_frame(rows[0], options)
    assert job.query.working_resolution == (64, 96) and job.query.refine_rotations
    engine = DepthEngine(Path(model), EngineOptions(intra_op_threads=2, provider="cpu"))
    expected = engine.estimate(job.query)
    np.testing.assert_allclose(written, expected.depth, atol=1e-5)
    record = json.loads((tmp_path / "out" / f"{FRAMES[0]}_refinement.json").read_text())
    assert record == {
        "rotation_corrections_deg": expected.rotation_corrections_deg,
        "depth_scale_correction": expected.depth_scale_correction,
    }
    default = engine.estimate(read_frame(rows[0], RequestOptions()).query).depth
    assert np.abs(written - default).max() > 1e-3


def test_the_actor_names_what_fails_and_writes_the_rest(tmp_path: Path, exported_models) -> None:
    """Blocks through the actor (no Ray): a truncated image fails every frame that uses it,
    naming the file; a frame whose files cannot be written (a folder in the way) fails alone
    while the others are written by the actor's threads."""
    from mvs2d_batch.plan import plan
    from mvs2d_batch.run import DepthActor, RequestOptions

    actor = DepthActor(str(exported_models("scannet")), 2, "cpu", "fp32", 0.0, RequestOptions())
    folder = small_folder(tmp_path / "room")

    def block(out: Path) -> dict[str, list]:
        rows = plan([folder], out, "camera_to_world", None, None, 2).rows
        return actor({key: np.array([row[key] for row in rows], dtype=object) for key in rows[0]})

    (tmp_path / "out" / "000001_depth.npy").mkdir(parents=True)
    answer = block(tmp_path / "out")
    assert answer["name"] == [f"out/{stem}" for stem in FRAMES]
    assert answer["error"][0] == answer["error"][2] == "" and answer["warnings"] == [""] * 3
    assert "000001_depth.npy" in answer["error"][1]
    assert [(tmp_path / "out" / f"{stem}_depth.png").is_file() for stem in FRAMES] == [
        True,
        False,
        True,
    ]
    image = folder / "rgb" / "000001.jpg"
    image.write_bytes(image.read_bytes()[:100])
    answer = block(tmp_path / "again")
    message = f"{image}: truncated or corrupt JPEG (no frame header)"
    assert answer["error"] == [message] * 3
