"""Write ``room/colmap/``: the sample room as a COLMAP text model whose unit is 0.05 m.

What an SfM run would give, made from the ground truth: the cameras of ``room/pose`` (world to
camera, translations in model units), and sparse points back-projected from each view's depth
map at random pixels, tracked in every view that sees them (they project inside it and its
depth map agrees within 2%). Needs numpy and Pillow: ``python examples/make_colmap.py``.
"""

from pathlib import Path

import numpy as np
from PIL import Image

ROOM = Path(__file__).resolve().parent / "room"
METRES_PER_UNIT = 0.05
POINTS_PER_VIEW = 150
VISIBLE_TOLERANCE = 0.02


def quaternion(rotation: np.ndarray) -> tuple[float, ...]:
    """(w, x, y, z) of a rotation matrix with trace > -1."""
    w = np.sqrt(max(0.0, 1 + np.trace(rotation))) / 2
    r = rotation
    return (
        w,
        (r[2, 1] - r[1, 2]) / (4 * w),
        (r[0, 2] - r[2, 0]) / (4 * w),
        (r[1, 0] - r[0, 1]) / (4 * w),
    )


def main() -> None:
    k = np.loadtxt(ROOM / "intrinsics.txt")[:3, :3]
    stems = sorted(p.stem for p in (ROOM / "rgb").glob("*.jpg"))
    camera_to_world = [np.loadtxt(ROOM / "pose" / f"{s}.txt") for s in stems]
    world_to_camera = [np.linalg.inv(p) for p in camera_to_world]
    depths = [np.asarray(Image.open(ROOM / "depth" / f"{s}.png"), np.float64) / 1000 for s in stems]
    height, width = depths[0].shape
    rng = np.random.default_rng(0)
    points = []
    for view, depth in enumerate(depths):
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(v), POINTS_PER_VIEW, replace=False)
        rays = np.stack([u[pick], v[pick], np.ones(POINTS_PER_VIEW)], 1) @ np.linalg.inv(k).T
        camera = rays * depth[v[pick], u[pick]][:, None]
        c2w = camera_to_world[view]
        points.append(camera @ c2w[:3, :3].T + c2w[:3, 3])
    world = np.concatenate(points)
    tracks: list[list[tuple[int, int]]] = [[] for _ in world]  # (IMAGE_ID, POINT2D_IDX)
    observations: list[list[str]] = [[] for _ in stems]  # per image: "X Y POINT3D_ID"
    for view, (w2c, depth) in enumerate(zip(world_to_camera, depths, strict=True)):
        camera = world @ w2c[:3, :3].T + w2c[:3, 3]
        pixel = camera @ k.T
        u, v = np.round(pixel[:, :2] / pixel[:, 2:]).T.astype(int)
        inside = (camera[:, 2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = np.zeros(len(world), bool)
        surface = depth[v[inside], u[inside]]
        seen[inside] = np.abs(surface - camera[inside, 2]) <= VISIBLE_TOLERANCE * camera[inside, 2]
        for point in np.flatnonzero(seen):
            tracks[point].append((view + 1, len(observations[view])))
            x, y = pixel[point, :2] / pixel[point, 2] + 0.5  # COLMAP: corner origin
            observations[view].append(f"{x:.3f} {y:.3f} {point + 1}")
    out = ROOM / "colmap"
    out.mkdir(exist_ok=True)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5  # COLMAP: corner origin
    (out / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {width} {height} {fx:.6f} {fy:.6f} {cx:.6f} {cy:.6f}\n"
    )
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
    ]
    for view, (stem, w2c) in enumerate(zip(stems, world_to_camera, strict=True)):
        q, t = quaternion(w2c[:3, :3]), w2c[:3, 3] / METRES_PER_UNIT
        pose = " ".join(f"{x:.9f}" for x in (*q, *t))
        lines += [f"{view + 1} {pose} 1 {stem}.jpg", " ".join(observations[view])]
    (out / "images.txt").write_text("\n".join(lines) + "\n")
    rows = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
    ]
    for number, (xyz, track) in enumerate(zip(world / METRES_PER_UNIT, tracks, strict=True)):
        seen_by = " ".join(f"{image} {index}" for image, index in track)
        rows.append(
            f"{number + 1} {xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f} 128 128 128 0.5 {seen_by}"
        )
    (out / "points3D.txt").write_text("\n".join(rows) + "\n")
    print(f"wrote {out}: {len(stems)} images, {len(world)} points, 1 unit = {METRES_PER_UNIT} m")


if __name__ == "__main__":
    main()
