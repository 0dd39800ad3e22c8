"""Synthetic multi-view samples: rendered views, exact depth, cameras, per-view camera effects.

A sample is a pure function of its seed. Training seeds are ``0 .. TEST_SEED_BASE - 1``; the test
split is the fixed seeds ``TEST_SEED_BASE + i``, never drawn in training.
"""

import functools
import hashlib
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from model_export.data.render import Scene, render_view
from model_export.data.scenes import (
    MAX_RELATIVE_ROTATION_DEG,
    CameraGroup,
    PlacementError,
    camera_group,
    clutter_scene,
    room_scene,
)

TEST_SEED_BASE = 1_000_000_000
WINDOW_STREAM = 1
"""Window origins come from ``default_rng([seed, WINDOW_STREAM])``: apart from the scene's draws."""


@dataclass(frozen=True)
class Framing:
    """What a sample's views show: whole ``size`` (H, W) frames, or ``size`` windows of
    ``full_size`` cameras (the full-resolution pixel scale at the window's cost), taken with
    focal lengths drawn uniformly in ``focal_range`` x the camera's width (None: the default
    lens, 0.81-0.99 x the width, about 54-63 degrees across). Aspect ratios are those of
    ``size`` and ``full_size``. ``pan_degrees``: the references look the source's way turned
    by up to this many degrees (a camera that pans while it moves: less of the source is in
    their view) instead of at the point the source looks at
    (:func:`model_export.data.scenes.camera_group`)."""

    size: tuple[int, int]
    full_size: tuple[int, int] | None = None
    focal_range: tuple[float, float] | None = None
    pan_degrees: float | None = None

    def __post_init__(self) -> None:
        full = self.full_size
        if full is not None and (full[0] < self.size[0] or full[1] < self.size[1]):
            raise ValueError(f"a {self.size} window does not fit a {full} frame")
        if self.focal_range is not None and not 0 < self.focal_range[0] <= self.focal_range[1]:
            raise ValueError(f"focal range {self.focal_range} must be 0 < low <= high")
        if self.pan_degrees is not None and not 0 <= self.pan_degrees <= MAX_RELATIVE_ROTATION_DEG:
            raise ValueError(
                f"pan {self.pan_degrees:g} degrees must be in [0, {MAX_RELATIVE_ROTATION_DEG:g}]"
            )

    @classmethod
    def parse(cls, text: str) -> "Framing":
        """``"192x256"`` (whole frames), ``"192x256@480x640"`` (windows of larger frames), either
        with ``_fLOW-HIGH`` (focal lengths in widths: ``"192x256@432x768_f0.6-1.2"``), then
        ``_panDEG`` or nothing (``"192x256@480x640_pan15"``)."""
        rest, _, pan = text.strip().partition("_pan")
        framing, _, focal = rest.partition("_f")
        window, _, full = framing.partition("@")
        try:
            low, high = (float(v) for v in focal.split("-")) if focal else (None, None)
            return cls(
                _size(window),
                _size(full) if full else None,
                (low, high) if focal else None,
                float(pan) if pan else None,
            )
        except ValueError as err:
            raise ValueError(
                f"framing {text!r}: expected HxW or HxW@HxW, then _fLOW-HIGH or nothing, then "
                f"_panDEG or nothing ({err})"
            ) from None

    def __str__(self) -> str:
        text = f"{self.size[0]}x{self.size[1]}"
        text += f"@{self.full_size[0]}x{self.full_size[1]}" if self.full_size else ""
        text += f"_f{self.focal_range[0]:g}-{self.focal_range[1]:g}" if self.focal_range else ""
        return text + (f"_pan{self.pan_degrees:g}" if self.pan_degrees is not None else "")


def _size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.split("x"))
    if height <= 0 or width <= 0:
        raise ValueError("sizes must be positive")
    return height, width


def window_origin(seed: int, framing: Framing) -> tuple[int, int]:
    """(y, x) of the window's top-left pixel in the full frame: (0, 0) for whole frames, else
    uniform over the windows that fit, a function of the seed."""
    if framing.full_size is None:
        return 0, 0
    rng = np.random.default_rng([seed, WINDOW_STREAM])
    (height, width), (full_height, full_width) = framing.size, framing.full_size
    return int(rng.integers(full_height - height + 1)), int(rng.integers(full_width - width + 1))


def camera_effects(
    image: torch.Tensor, rng: np.random.Generator, generator: torch.Generator
) -> torch.Tensor:
    """Per-view gain (with a slight colour cast), blur (30% of views) and sensor noise."""
    gain = rng.uniform(0.8, 1.2) * rng.uniform(0.95, 1.05, size=3)
    image = image * torch.tensor(gain, dtype=image.dtype, device=image.device).reshape(3, 1, 1)
    if rng.random() < 0.3:
        sigma = rng.uniform(0.3, 1.0)
        taps = torch.arange(-2, 3, dtype=image.dtype, device=image.device)
        kernel = torch.exp(-(taps**2) / (2 * sigma**2))
        kernel = kernel / kernel.sum()
        image = F.conv2d(
            F.pad(image[:, None], (2, 2, 0, 0), mode="replicate"), kernel.reshape(1, 1, 1, 5)
        )
        image = F.conv2d(F.pad(image, (0, 0, 2, 2), mode="replicate"), kernel.reshape(1, 1, 5, 1))[
            :, 0
        ]
    sigma = rng.uniform(0.0, 0.02)
    noise = torch.randn(image.shape, generator=generator).to(image.device)
    return (image + sigma * noise).clamp(0, 1)


def draw_scene(
    seed: int, views: int = 3, size: tuple[int, int] = (192, 256)
) -> tuple[Scene, CameraGroup]:
    """The scene and cameras that :func:`render_sample` renders for ``seed``."""
    scene, cameras, _ = _draw(
        np.random.default_rng(seed), torch.Generator().manual_seed(seed), views, size
    )
    return scene, cameras


def _draw(
    rng: np.random.Generator,
    generator: torch.Generator,
    views: int,
    size: tuple[int, int],
    full_size: tuple[int, int] | None = None,
    origin: tuple[int, int] = (0, 0),
    focal_range: tuple[float, float] | None = None,
    pan_degrees: float | None = None,
) -> tuple[Scene, CameraGroup, int]:
    kind = int(rng.integers(2))
    while True:  # deterministic: a scene with no room for the cameras is redrawn from the same rng
        scene, layout = (room_scene if kind == 0 else clutter_scene)(rng, generator)
        try:
            cameras = camera_group(
                rng, scene, layout, views, size, full_size, origin, focal_range, pan_degrees
            )
            return scene, cameras, kind
        except PlacementError:
            continue


def render_sample(
    seed: int,
    views: int = 3,
    size: tuple[int, int] = (192, 256),
    device: str = "cpu",
    with_camera_effects: bool = True,
    full_size: tuple[int, int] | None = None,
    focal_range: tuple[float, float] | None = None,
    pan_degrees: float | None = None,
) -> dict[str, torch.Tensor]:
    """One posed multi-view sample (``with_camera_effects=False``: the bare, photo-consistent
    renders; ``full_size``: each view is the ``size`` window at :func:`window_origin` of a
    ``full_size`` camera, the same scene and cameras as the whole ``full_size`` sample;
    ``focal_range``, ``pan_degrees``: see :class:`Framing`).

    Returns:
        ``images`` [V, 3, H, W] in [0, 1] (source first), ``depths`` [V, H, W] z-depth in metres
        (0 where nothing was hit), ``intrinsics`` [V, 3, 3] (of the window), ``world_to_camera``
        [V, 4, 4] float64, ``kind`` (0 room, 1 clutter), ``window`` (y, x, full H, full W).
    """
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    framing = Framing(size, full_size, focal_range, pan_degrees)
    origin = window_origin(seed, framing)
    scene, cameras, kind = _draw(
        rng, generator, views, size, full_size, origin, focal_range, pan_degrees
    )
    scene = scene.to(device)
    images, depths = [], []
    for k, extrinsics in zip(cameras.intrinsics, cameras.world_to_camera, strict=True):
        image, depth = render_view(scene, k.to(device), extrinsics.float().to(device), size)
        images.append(camera_effects(image, rng, generator) if with_camera_effects else image)
        depths.append(depth)
    return {
        "images": torch.stack(images).cpu(),
        "depths": torch.stack(depths).cpu(),
        "intrinsics": cameras.intrinsics,
        "world_to_camera": cameras.world_to_camera,
        "kind": torch.tensor(kind),
        "window": torch.tensor([*origin, *(full_size or size)]),
    }


RENDERER_MODULES = ("render.py", "scenes.py", "synthetic.py", "textures.py")
"""The modules a sample's render depends on (this package's others, such as ``sequences``, do
not: changing them must not send a scene pool to be rendered again)."""


def render_framed(seed: int, views: int, framing: Framing) -> dict[str, torch.Tensor]:
    """:func:`render_sample` of ``seed`` as ``framing`` says."""
    return render_sample(
        seed,
        views,
        framing.size,
        full_size=framing.full_size,
        focal_range=framing.focal_range,
        pan_degrees=framing.pan_degrees,
    )


@functools.cache
def renderer_fingerprint() -> str:
    """A hash of the renderer's source (:data:`RENDERER_MODULES`): part of every cache path, so
    that samples rendered by other code are never read back as this code's renders."""
    digest = hashlib.sha256()
    for name in RENDERER_MODULES:
        digest.update((Path(__file__).parent / name).read_bytes())
    return digest.hexdigest()[:12]


class SampleCache:
    """Rendered samples kept on disk, exact float32 copies:
    ``folder/<views>v_<framing>_<renderer_fingerprint()>/<seed>.pt``, the framing as
    ``str(Framing)`` writes it with ``@`` as ``_of_`` (``3v_192x256_of_480x640_pan15_...``).

    A sample is a pure function of (seed, views, framing) for one renderer, so a cached file stands
    for its render. Files are written atomically (a crash mid-write leaves no partial file).
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def path(self, seed: int, views: int, framing: Framing) -> Path:
        group = f"{views}v_{framing}_{renderer_fingerprint()}".replace("@", "_of_")
        return self.folder / group / f"{seed}.pt"

    def sample(self, seed: int, views: int, framing: Framing) -> dict[str, torch.Tensor]:
        """The cached render of ``seed``, rendered and stored first if it is not there."""
        path = self.path(seed, views, framing)
        if path.exists():
            return torch.load(path, weights_only=True)
        sample = render_framed(seed, views, framing)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(f"{path.stem}.{os.getpid()}.tmp")
        torch.save(sample, temporary)
        temporary.replace(path)
        return sample


class SyntheticDataset(torch.utils.data.Dataset):
    """``split="train"``: sample i has seed ``offset + i``; ``"test"``: seed TEST_SEED_BASE + i.

    ``scene_pool`` > 0 repeats the first ``scene_pool`` seeds (sample i has seed
    ``base + i % scene_pool``), so that with a ``cache`` each scene is rendered once.

    ``framings``: sample i is shown as ``framings[(i // batch_size) % len(framings)]``, so one
    training step's batch shares a size and steps cycle through the framings (default: whole
    ``size`` frames).
    """

    def __init__(
        self,
        split: str,
        length: int,
        views: int = 3,
        size: tuple[int, int] = (192, 256),
        offset: int = 0,
        scene_pool: int = 0,
        cache: SampleCache | None = None,
        framings: tuple[Framing, ...] = (),
        batch_size: int = 1,
    ) -> None:
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if scene_pool < 0:
            raise ValueError(f"scene_pool must be >= 0 (0 = no pool), got {scene_pool}")
        base = TEST_SEED_BASE if split == "test" else offset
        if split == "train" and offset + length > TEST_SEED_BASE:
            raise ValueError("training seeds would reach the test split")
        self.length = length
        self.distinct_seeds = range(base, base + min(length, scene_pool or length))
        """The seeds this dataset draws from, each once."""
        self.views, self.size, self.cache = views, size, cache
        self.framings, self.batch_size = framings or (Framing(size),), batch_size

    def framing(self, index: int) -> Framing:
        return self.framings[(index // self.batch_size) % len(self.framings)]

    def distinct_renders(self) -> set[tuple[int, Framing]]:
        """The (seed, framing) pairs this dataset shows, each once."""
        if len(self.framings) == 1:
            return {(seed, self.framings[0]) for seed in self.distinct_seeds}
        return {(self.seed(i), self.framing(i)) for i in range(self.length)}

    def __len__(self) -> int:
        return self.length

    def seed(self, index: int) -> int:
        if not 0 <= index < self.length:
            raise IndexError(f"sample {index} of a dataset of {self.length}")
        return self.distinct_seeds[index % len(self.distinct_seeds)]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        seed, framing = self.seed(index), self.framing(index)
        if self.cache is None:
            return render_framed(seed, self.views, framing)
        return self.cache.sample(seed, self.views, framing)


def _render_into_cache(job: tuple[SampleCache, int, Framing, int]) -> None:
    """One pool worker's job: (cache, views, framing, seed)."""
    cache, views, framing, seed = job
    torch.set_num_threads(1)
    cache.sample(seed, views, framing)


def fill_cache(datasets: list[SyntheticDataset], workers: int) -> int:
    """Render every distinct seed of ``datasets`` that their cache lacks, in ``workers``
    single-threaded processes; returns how many were rendered."""
    jobs = []
    for dataset in datasets:
        if dataset.cache is None:
            raise ValueError("fill_cache needs datasets with a cache")
        for seed, framing in sorted(
            dataset.distinct_renders(), key=lambda job: (job[0], str(job[1]))
        ):
            if not dataset.cache.path(seed, dataset.views, framing).exists():
                jobs.append((dataset.cache, dataset.views, framing, seed))
    if not jobs:  # nothing to render: start no processes
        return 0
    with multiprocessing.get_context("spawn").Pool(max(workers, 1)) as pool:
        done = pool.imap_unordered(_render_into_cache, jobs, chunksize=4)
        for _ in tqdm(done, total=len(jobs), desc="render pool", dynamic_ncols=True):
            pass
    return len(jobs)
