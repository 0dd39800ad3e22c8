"""The SDK against a real server: results, typed errors, retries, connection failures."""

import asyncio
import contextlib
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE

from mvs2d_client import (
    AsyncClient,
    BadRequestError,
    Client,
    InvalidInputError,
    PayloadTooLargeError,
    ServiceConnectionError,
    ServiceUnavailableError,
    UnsupportedMediaTypeError,
)
from mvs2d_client.cli import main
from mvs2d_client.client import RetryPolicy
from mvs2d_client.png import encode_png

WORKING = (96, 128)


def frames_request(views: dict, **overrides) -> dict:
    """Keyword arguments of ``depth`` for the real ScanNet frames."""
    request = dict(
        source=views["images"][0],
        references=views["images"][1:],
        intrinsics=views["K"],
        poses=views["poses"],
        pose_convention="world_to_camera",
        working_resolution=WORKING,
    )
    return request | overrides


def test_result_equals_the_engine_in_process(server, views) -> None:
    expected_path = os.environ.get("MVS2D_EXPECTED_DEPTH")
    if not expected_path:
        pytest.fail(
            "set MVS2D_EXPECTED_DEPTH (tests/test_client_package.py writes the engine's result)"
        )
    expected = np.load(expected_path)
    with Client(server.url) as client:
        result = client.depth(**frames_request(views))
        assert client.ready() and client.model()["variant"] == "scannet"
    assert result.depth.shape == (480, 640) and result.depth.dtype == np.float32
    np.testing.assert_allclose(result.depth, expected["depth"], atol=1e-5)
    np.testing.assert_allclose(result.confidence, expected["confidence"], atol=1e-5)
    assert result.uncertainty is None and result.depth_unit == "m"
    assert result.model_id.startswith("scannet-") and result.working_resolution == WORKING
    assert "inference" in result.timings_ms and result.request_id


def test_the_async_client_gives_the_same(server, views) -> None:
    async def run():
        async with AsyncClient(server.url) as client:
            return await client.depth(**frames_request(views))

    with Client(server.url) as client:
        sync = client.depth(**frames_request(views))
    np.testing.assert_array_equal(asyncio.run(run()).depth, sync.depth)


def test_arrays_and_bytes_are_accepted(server, views) -> None:
    source = np.zeros((96, 128, 3), np.uint8)
    source[::8] = 255
    k = views["K"] * [[0.2], [0.2], [1]]
    with Client(server.url) as client:
        result = client.depth(
            source,
            [views["images"][1].read_bytes()],
            np.stack([k, views["K"]]),
            views["poses"][:2],
            "world_to_camera",
        )
    assert result.depth.shape == (96, 128)


@pytest.mark.parametrize(
    ("source", "error", "message"),
    [
        (b"\xff\xd8\xff\xe0junk\xff\xd9", BadRequestError, "source"),
        (encode_png(np.zeros((4, 4), np.uint8))[:40], BadRequestError, "truncated PNG"),
        (b"GIF89a" + bytes(20), UnsupportedMediaTypeError, "not a JPEG or PNG"),
    ],
)
def test_server_errors_become_typed_exceptions(server, views, source, error, message) -> None:
    with Client(server.url, retries=0) as client, pytest.raises(error) as caught:
        client.depth(source, views["images"][1:], views["K"], views["poses"], "world_to_camera")
    assert message in caught.value.detail and caught.value.request_id


def test_too_large_and_invalid(server, views) -> None:
    import struct
    import zlib

    header = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    bomb = (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", 13)
        + b"IHDR"
        + header
        + struct.pack(">I", zlib.crc32(b"IHDR" + header))
    )
    bad = views["poses"].copy()
    bad[1, 0, 0] = 3.0
    with Client(server.url, retries=0) as client:
        with pytest.raises(PayloadTooLargeError, match="pixels"):
            client.depth(bomb, views["images"][1:], views["K"], views["poses"], "world_to_camera")
        with pytest.raises(InvalidInputError) as caught:
            client.depth(
                views["images"][0], views["images"][1:], views["K"], bad, "world_to_camera"
            )
    assert (
        caught.value.field == "poses"
        and caught.value.view == 1
        and "orthonormal" in caught.value.detail
    )


@dataclass(frozen=True)
class _WatchedPolicy(RetryPolicy):
    """The client's own policy, recording the Retry-After of each wait it is asked for."""

    waits: list = field(default_factory=list)
    refused: threading.Event = field(default_factory=threading.Event)

    def delay(self, attempt: int, retry_after: str | None) -> float:
        self.waits.append(retry_after)
        self.refused.set()
        return super().delay(attempt, retry_after)


def test_a_503_with_retry_after_is_retried_then_succeeds(server, views) -> None:
    """queue_size = 1: three callers that keep sending hold the one inference and the one queue
    place, so a fourth request is refused with 503 and Retry-After; once they stop, its retry
    succeeds. Not timed: the callers stop only after the refusal was seen."""
    import httpx

    policy = _WatchedPolicy(retries=10)
    before = _count_503(httpx.get(f"{server.url}/metrics").text)

    def busy() -> None:
        with Client(server.url, retries=0) as c:
            while not policy.refused.is_set():
                with contextlib.suppress(ServiceUnavailableError):
                    c.depth(**frames_request(views, working_resolution=(480, 640)))

    threads = [threading.Thread(target=busy) for _ in range(3)]
    for t in threads:
        t.start()
    with Client(server.url, retries=10) as client:
        client.policy = policy
        # a request may slip into a place freed between two of the callers' sends: send again
        for _ in range(20):
            result = client.depth(**frames_request(views))
            if policy.waits:
                break
    policy.refused.set()
    for t in threads:
        t.join()
    assert result.depth.shape == (480, 640)
    assert "1" in policy.waits  # the server's Retry-After: 1 of a full queue was honoured
    assert _count_503(httpx.get(f"{server.url}/metrics").text) > before


def _count_503(metrics: str) -> float:
    total = 0.0
    for line in metrics.splitlines():
        if (
            line.startswith("mvs2d_requests_total")
            and 'route="/depth"' in line
            and 'status="503"' in line
        ):
            total += float(line.split()[-1])
    return total


def test_a_dead_server_gives_a_clear_connection_error(views) -> None:
    with (
        Client("http://127.0.0.1:9", retries=1, timeout=2) as client,
        pytest.raises(ServiceConnectionError) as caught,
    ):
        client.model()
    assert "cannot reach http://127.0.0.1:9" in str(caught.value)
    assert not Client("http://127.0.0.1:9").ready()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"timeout": 0}, "timeout must be a finite number of seconds > 0 or None, got 0"),
        ({"timeout": float("inf")}, "timeout must be a finite number of seconds > 0 or None"),
        ({"retries": -1}, "retries must be a whole number >= 0, got -1"),
        ({"retries": 1.5}, "retries must be a whole number >= 0, got 1.5"),
    ],
)
def test_client_settings_out_of_range_are_refused(options: dict, message: str) -> None:
    """At construction, for both clients (a timeout of 0 failed every request as a
    connection error; negative retries sent none)."""
    for make in (Client, AsyncClient):
        with pytest.raises(ValueError, match=message.replace("(", r"\(")):
            make("http://127.0.0.1:9", **options)
    with pytest.raises(ValueError, match="finite and >= 0"):
        RetryPolicy(backoff_s=-1)
    Client("http://127.0.0.1:9", timeout=None).close()  # None: no timeout


def test_the_servers_warnings_reach_the_caller(server, views, tmp_path, capsys) -> None:
    """A reference the server says cannot help (the source again, at its own pose: no
    baseline) comes back in ``DepthResult.warnings``, and ``mvs2d-client depth`` prints it."""
    request = frames_request(views, references=views["images"][:2], poses=views["poses"][[0, 0, 1]])
    with Client(server.url) as client:
        (warning,) = client.depth(**request).warnings
    assert warning.startswith("references[0]: 0 from the source (the poses' unit)")

    pose_files = []
    for index, pose in zip((0, 0, 1), views["poses"][[0, 0, 1]], strict=True):
        pose_files.append(tmp_path / f"pose{len(pose_files)}_{index}.txt")
        np.savetxt(pose_files[-1], pose)
    command = ["--server", server.url, "depth", "--source", str(views["images"][0])]
    command += ["--reference", str(views["images"][0]), "--reference", str(views["images"][1])]
    command += ["--intrinsics", str(EXAMPLE / "intrinsics.txt")]
    command += ["--pose-convention", "world_to_camera", "--poses", *map(str, pose_files)]
    assert main([*command, "--working-resolution", "96x128", "--out", str(tmp_path / "d.png")]) == 0
    printed = capsys.readouterr()
    assert f"warning: {warning}" in printed.err.splitlines()
    assert not any(line.startswith("warning:") for line in printed.out.splitlines())


def test_refined_rotations_come_back(server, views, capsys, tmp_path) -> None:
    with Client(server.url) as client:
        result = client.depth(**frames_request(views), refine_rotations=True)
        plain = client.depth(**frames_request(views))
    assert len(result.rotation_corrections_deg) == 2 and plain.rotation_corrections_deg is None
    assert 0.8 < result.depth_scale_correction < 1.2 and plain.depth_scale_correction is None
    pose_files = []
    for index, pose in enumerate(views["poses"]):
        pose_files.append(tmp_path / f"pose{index}.txt")
        np.savetxt(pose_files[-1], pose)
    command = ["--server", server.url, "depth", "--source", str(views["images"][0])]
    for image in views["images"][1:]:
        command += ["--reference", str(image)]
    command += ["--intrinsics", str(EXAMPLE / "intrinsics.txt"), "--refine-rotations"]
    command += ["--pose-convention", "world_to_camera", "--poses", *map(str, pose_files)]
    assert main([*command, "--working-resolution", "96x128", "--out", str(tmp_path / "d.npy")]) == 0
    printed = capsys.readouterr().out
    assert "references' rotations refined by " in printed
    assert "depth multiplied by " in printed


def offline_depth_command(views: dict, tmp_path: Path, intrinsics: Path, out: Path) -> list[str]:
    """``mvs2d-client depth`` for the first two real frames, aimed at a URL where nothing
    listens (with no retries), their poses written to ``tmp_path``."""
    pose_files = []
    for index, pose in enumerate(views["poses"][:2]):
        pose_files.append(tmp_path / f"pose{index}.txt")
        np.savetxt(pose_files[-1], pose)
    command = ["--server", "http://127.0.0.1:9", "--retries", "0", "depth"]
    command += ["--source", str(views["images"][0]), "--reference", str(views["images"][1])]
    command += ["--intrinsics", str(intrinsics), "--pose-convention", "world_to_camera"]
    return [*command, "--poses", *map(str, pose_files), "--out", str(out)]


@pytest.mark.parametrize(
    ("out", "status", "message"),
    [
        ("d.tiff", 2, "expected a .png or .npy file, got"),
        ("missing/d.png", 2, "--out: the folder"),
    ],
    ids=["unknown suffix", "missing folder"],
)
def test_an_output_it_cannot_write_is_refused_before_the_request(
    views, tmp_path, capsys, out, status, message
) -> None:
    """No server runs here: the command must stop before it sends anything."""
    command = offline_depth_command(views, tmp_path, EXAMPLE / "intrinsics.txt", tmp_path / out)
    try:
        code = main(command)
    except SystemExit as stopped:  # argparse's refusal of the option
        code = stopped.code
    assert code == status
    assert message in capsys.readouterr().err
    assert not list(tmp_path.glob("d.*")) and not (tmp_path / "missing").exists()


def test_a_camera_file_that_is_not_numbers_is_named(views, tmp_path, capsys) -> None:
    """A JSON file given as --intrinsics: the error names it (no server runs here)."""
    intrinsics = EXAMPLE / "metadata.json"
    assert main(offline_depth_command(views, tmp_path, intrinsics, tmp_path / "d.png")) == 1
    assert f"{intrinsics}: not rows of numbers" in capsys.readouterr().err


def test_scannets_4x4_intrinsics_are_taken(views, tmp_path, capsys) -> None:
    """ScanNet's intrinsic_color.txt is 4x4: read as its 3x3 (the command gets as far as the
    request, which nothing here answers)."""
    k = np.eye(4)
    k[:3, :3] = views["K"]
    np.savetxt(tmp_path / "intrinsic_color.txt", k)
    intrinsics = tmp_path / "intrinsic_color.txt"
    assert main(offline_depth_command(views, tmp_path, intrinsics, tmp_path / "d.png")) == 1
    assert "cannot reach http://127.0.0.1:9" in capsys.readouterr().err
