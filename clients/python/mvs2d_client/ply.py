"""Binary PLY point clouds, written as the points come (memory does not grow with the cloud)."""

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

GREY = np.array([200, 200, 200], np.uint8)
"""The colour of points whose image is not read (no Pillow)."""


class PlyWriter:
    """Vertices ``x y z`` (float32), optional ``nx ny nz`` (float32) and ``red green blue``
    (uint8), little-endian. Records go to a temporary file beside ``path``; closing writes the
    header with the count and moves the file into place (atomic: a reader never sees half).
    Used as a context manager; on an error nothing is left behind."""

    def __init__(self, path: str | Path, normals: bool = False) -> None:
        self.path, self.normals, self.count = Path(path), normals, 0
        fields = [("xyz", "<f4", 3)] + ([("normal", "<f4", 3)] if normals else [])
        self.dtype = np.dtype([*fields, ("rgb", "u1", 3)])
        self.body = tempfile.TemporaryFile(dir=self.path.parent)  # noqa: SIM115 (closed in close)

    def add(
        self, points: np.ndarray, colours: np.ndarray, normals: np.ndarray | None = None
    ) -> None:
        """Appends [M, 3] points, [M, 3] uint8 colours and (with normals) [M, 3] normals."""
        record = np.zeros(len(points), self.dtype)
        record["xyz"], record["rgb"] = points, colours
        if self.normals:
            record["normal"] = normals
        self.body.write(record.tobytes())
        self.count += len(points)

    def close(self) -> int:
        """Writes the file; returns the vertex count."""
        properties = "property float x\nproperty float y\nproperty float z\n"
        if self.normals:
            properties += "property float nx\nproperty float ny\nproperty float nz\n"
        header = (
            f"ply\nformat binary_little_endian 1.0\nelement vertex {self.count}\n{properties}"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        )
        partial = self.path.with_name(self.path.name + ".partial")
        with partial.open("wb") as out:
            out.write(header.encode())
            self.body.seek(0)
            shutil.copyfileobj(self.body, out)
        self.body.close()
        os.replace(partial, self.path)
        return self.count

    def __enter__(self) -> "PlyWriter":
        return self

    def __exit__(self, error_type: type | None, *rest: object) -> None:
        if error_type is None:
            self.close()
        else:
            self.body.close()
