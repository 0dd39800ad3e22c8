"""``mvs2d-train``: train MVS2D on synthetic scenes (or fine-tune an original checkpoint).

The paper's recipe: Adam, lr 2e-4, L1 loss on the depth of valid pixels (ground truth inside the
variant's depth range); for variants with the confidence head, the Laplacian loss
|d - gt| / b + log b with b = exp(log_uncertainty) clamped to [min_conf, max_conf]; colour
augmentation shared by the views of a sample. The run state (model, optimiser, step) is saved to
``out_dir/last.pt`` every ``checkpoint_every`` steps, and ``--resume`` continues it exactly: the
sample seeds of step s are fixed (``s * batch_size + j``, modulo ``scene_pool`` if set).
Losses, data waits, validation metrics and each (re)start's device and precision are appended
to ``out_dir/log.jsonl``.
"""

import argparse
import json
import logging
import time
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import torch
from tqdm import tqdm

from model_export.batching import network_inputs
from model_export.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from model_export.config import get_config
from model_export.data.synthetic import SampleCache, SyntheticDataset, fill_cache
from model_export.metrics import depth_metrics, mean_metrics
from model_export.mvs2d import MVS2D
from model_export.official import load_official_checkpoint

log = logging.getLogger("mvs2d.train")

TRAINING_DATA = (
    "synthetic rendered rooms and object clutter (model_export.data; scikit-image photos and "
    "procedural textures), 3-view groups, 5-50 cm baselines"
)
VALIDATION_SEED_BASE = 900_000_000
"""Validation seeds: disjoint from training (steps never reach them) and from the test split."""
CONFIDENCE_CLAMP = {"dtu": (0.01, 50.0)}
DEFAULT_CONFIDENCE_CLAMP = (2e-4, 3.0)


@dataclass(frozen=True)
class TrainConfig:
    variant: str = "scannet"
    steps: int = 1000
    batch_size: int = 4
    learning_rate: float = 2e-4
    height: int = 192
    width: int = 256
    views: int = 3
    precision: str = "auto"
    """``fp32``, ``bf16`` (autocast) or ``auto`` (bf16 on CUDA and on CPUs with bf16 matmul)."""
    num_workers: int = 1
    log_every: int = 20
    validate_every: int = 500
    checkpoint_every: int = 100
    validation_samples: int = 24
    out_dir: str = "runs/train"
    init_official: str = ""
    """Fine-tune from an original release checkpoint (model.pth) of ``variant``."""
    init_checkpoint: str = ""
    """Fine-tune from one of our safetensors checkpoints."""
    seed: int = 0
    scene_pool: int = 0
    """0: every sample a new scene; P > 0: training repeats the first P seeds (see sample_cache)."""
    sample_cache: str = ""
    """Folder of rendered samples (``SampleCache``); "" renders every sample anew."""


def load_train_config(path: Path | None, overrides: dict[str, object]) -> TrainConfig:
    """Defaults, then the TOML file, then the non-None flag values."""
    values: dict[str, object] = {}
    if path is not None:
        values.update(tomllib.loads(path.read_text()))
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{path}: unknown settings {unknown}; known: {sorted(known)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TrainConfig(**values)


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype (None = fp32)."""
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if precision != "auto":
        raise ValueError(f"precision must be fp32, bf16 or auto, got {precision!r}")
    if device.type == "cuda":
        return torch.bfloat16
    return torch.bfloat16 if cpu_has_bf16_matmul() else None


def cpu_has_bf16_matmul(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU multiplies bf16 natively (Linux flags ``avx512_bf16`` or ``amx_bf16``;
    False where unreadable).

    ``torch.backends.cpu.get_cpu_capability()`` names only the vector width ("AVX512"), which
    does not tell. On this project's 2-core machines bf16 autocast trains 1.7x (AVX512-BF16, AMD
    EPYC; benchmarks/train_precision.py) to 2.3x (AMX, Intel; DESIGN.md) faster than fp32.
    """
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    flags = {
        flag
        for line in text.splitlines()
        if line.startswith("flags")
        for flag in line.split(":", 1)[1].split()
    }
    return bool(flags & {"avx512_bf16", "amx_bf16"})


def colour_augment(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Brightness, contrast and saturation jitter, one draw per sample for all its views.

    images: [B, V, 3, H, W] in [0, 1].
    """
    batch = images.shape[0]
    draw = lambda low, high: low + (high - low) * torch.rand(batch, 1, 1, 1, 1, generator=generator)  # noqa: E731
    brightness, contrast, saturation = draw(0.8, 1.2), draw(0.8, 1.2), draw(0.8, 1.2)
    images = images * brightness
    mean = images.mean(dim=(2, 3, 4), keepdim=True)
    images = (images - mean) * contrast + mean
    grey = images.mean(dim=2, keepdim=True)
    return ((images - grey) * saturation + grey).clamp(0, 1)


def depth_loss(
    outputs: dict[str, torch.Tensor], target: torch.Tensor, model: MVS2D
) -> torch.Tensor:
    """L1 (or Laplacian, with the head) over pixels whose ground truth is in the depth range."""
    config = model.config
    valid = (target >= config.min_depth) & (target <= config.max_depth)
    depth = outputs["depth"].float()
    error = (depth - target).abs()
    if config.confidence_head:
        low, high = CONFIDENCE_CLAMP.get(config.variant, DEFAULT_CONFIDENCE_CLAMP)
        scale = outputs["log_uncertainty"].float().exp().clamp(low, high)
        error = error / scale + scale.log()
    return (error * valid).sum() / valid.sum().clamp_min(1)


def build_initial_model(config: TrainConfig) -> MVS2D:
    if config.init_official:
        return load_official_checkpoint(config.init_official, config.variant)
    if config.init_checkpoint:
        return load_checkpoint(config.init_checkpoint)
    torch.manual_seed(config.seed)
    return MVS2D(get_config(config.variant, training_resolution=(config.height, config.width)))


def _cache(config: TrainConfig) -> SampleCache | None:
    return SampleCache(config.sample_cache) if config.sample_cache else None


def training_dataset(config: TrainConfig) -> SyntheticDataset:
    """Step s, sample j has index s * batch_size + j."""
    return SyntheticDataset(
        "train",
        config.steps * config.batch_size,
        config.views,
        (config.height, config.width),
        offset=config.seed * 10_000_000,
        scene_pool=config.scene_pool,
        cache=_cache(config),
    )


def validation_dataset(config: TrainConfig) -> SyntheticDataset:
    return SyntheticDataset(
        "train",
        config.validation_samples,
        config.views,
        (config.height, config.width),
        offset=VALIDATION_SEED_BASE,
        cache=_cache(config),
    )


def render_pool(config: TrainConfig, workers: int) -> int:
    """Render the training pool and the validation samples into ``sample_cache``; returns how
    many were missing."""
    if not config.sample_cache or not config.scene_pool:
        raise ValueError("rendering a pool needs scene_pool > 0 and a sample_cache folder")
    return fill_cache([training_dataset(config), validation_dataset(config)], workers)


@torch.inference_mode()
def validate(model: MVS2D, config: TrainConfig, device: torch.device) -> dict[str, float]:
    """Mean depth metrics on the fixed validation seeds."""
    dataset = validation_dataset(config)
    was_training = model.training
    model.eval()
    per_sample = []
    for index in range(len(dataset)):
        sample = dataset[index]
        inputs = network_inputs(
            sample["images"][None].to(device),
            sample["intrinsics"][None],
            sample["world_to_camera"][None],
        )
        depth = model(*inputs)["depth"][0, 0].float().cpu().numpy()
        gt = sample["depths"][0].numpy()
        per_sample.append(depth_metrics(depth, gt, model.config.min_depth, model.config.max_depth))
    model.train(was_training)
    return mean_metrics(per_sample)


class _StepSampler(torch.utils.data.Sampler[int]):
    """Indices from ``first * batch``: step s always sees samples s*batch .. s*batch+batch-1."""

    def __init__(self, first_step: int, steps: int, batch_size: int) -> None:
        self.indices = range(first_step * batch_size, steps * batch_size)

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def train(config: TrainConfig, resume: bool = False) -> Path:
    """Run (or resume) training; returns the path of the final safetensors checkpoint."""
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    autocast_dtype = resolve_precision(config.precision, device)
    state_path = out / "last.pt"
    model = build_initial_model(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    step, start = 0, starting_point(config)
    if resume and state_path.exists():
        state = torch.load(state_path, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, start = int(state["step"]), state.get("started_from", start)
        log.info("resumed %s at step %d", state_path, step)
    elif resume:
        log.info("nothing to resume in %s: starting at step 0", out)
    (out / "config.json").write_text(json.dumps(asdict(config), indent=2))
    loader = torch.utils.data.DataLoader(
        training_dataset(config),
        batch_size=config.batch_size,
        sampler=_StepSampler(step, config.steps, config.batch_size),
        num_workers=config.num_workers,
        worker_init_fn=_one_thread,
        persistent_workers=config.num_workers > 0,
    )
    model.train()
    log_file = (out / "log.jsonl").open("a")
    precision = "fp32" if autocast_dtype is None else "bf16"
    log_file.write(
        json.dumps({"step": step, "start": {"device": str(device), "precision": precision}}) + "\n"
    )
    log.info("training on %s in %s from step %d", device, precision, step)
    progress = tqdm(total=config.steps, initial=step, desc="train", dynamic_ncols=True)
    started, data_wait = time.perf_counter(), 0.0
    fetch_start = time.perf_counter()
    for batch in loader:
        data_wait += time.perf_counter() - fetch_start
        generator = torch.Generator().manual_seed(step)
        images = colour_augment(batch["images"], generator).to(device)
        inputs = network_inputs(images, batch["intrinsics"], batch["world_to_camera"])
        target = batch["depths"][:, :1].to(device)
        with torch.autocast(
            device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None
        ):
            outputs = model(*inputs)
        loss = depth_loss(outputs, target, model)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        progress.update(1)
        progress.set_postfix(loss=f"{loss.item():.4f}")
        if step % config.log_every == 0:
            elapsed = time.perf_counter() - started
            record = {"step": step, "loss": loss.item(), "seconds": elapsed, "data_wait": data_wait}
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
        if step % config.checkpoint_every == 0 or step == config.steps:
            _save_state(state_path, model, optimizer, step, start)
        if step % config.validate_every == 0 or step == config.steps:
            metrics = validate(model, config, device)
            log_file.write(json.dumps({"step": step, "validation": metrics}) + "\n")
            log_file.flush()
            progress.write(
                f"step {step}: validation abs_rel {metrics['abs_rel']:.4f} "
                f"delta_1.25 {metrics['delta_1.25']:.3f}"
            )
        fetch_start = time.perf_counter()
    progress.close()
    final = out / "model.safetensors"
    save_checkpoint(
        model.cpu().eval(),
        final,
        extra={"weights": provenance(config, step, start), "training_data": TRAINING_DATA},
    )
    return final


def starting_point(config: TrainConfig) -> str:
    """What the run's first weights are ("" = random init), read when the run starts and kept
    in its state, so that a later change to the initial file cannot change the record."""
    if config.init_official:
        return f"original release checkpoint {Path(config.init_official).name}"
    if config.init_checkpoint:
        return read_checkpoint_metadata(config.init_checkpoint).get("weights", "unknown")
    return ""


def provenance(config: TrainConfig, step: int, start: str) -> str:
    """What a checkpoint of this run at ``step`` is: its ``start`` and its training."""
    scenes = f"a pool of {config.scene_pool}" if config.scene_pool else "fresh"
    trained = f"{step} steps of batch {config.batch_size} on {scenes} synthetic scenes"
    return (
        f"{start}; then mvs2d-train {trained}" if start else f"mvs2d-train from scratch, {trained}"
    )


def _one_thread(_worker: int) -> None:
    torch.set_num_threads(1)


def snapshot(out_dir: Path, path: Path, dtype: torch.dtype = torch.float16) -> int:
    """Write the run's latest state (``out_dir/last.pt``) as a safetensors checkpoint; returns its step."""
    config = TrainConfig(**json.loads((out_dir / "config.json").read_text()))
    state = torch.load(out_dir / "last.pt", map_location="cpu", weights_only=True)
    model = build_initial_model(replace(config, init_official="", init_checkpoint=""))
    model.load_state_dict(state["model"])
    step = int(state["step"])
    start = state["started_from"] if "started_from" in state else starting_point(config)
    extra = {"weights": provenance(config, step, start), "training_data": TRAINING_DATA}
    save_checkpoint(model.eval(), path, dtype=dtype, extra=extra)
    return step


def _save_state(
    path: Path, model: MVS2D, optimizer: torch.optim.Optimizer, step: int, started_from: str
) -> None:
    """Atomically write the run state (a crash mid-write leaves the previous one)."""
    temporary = path.with_suffix(".tmp")
    state = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "started_from": started_from,
    }
    torch.save(state, temporary)
    temporary.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mvs2d-train", description=__doc__.split("\n")[0])
    parser.add_argument("--config", type=Path, help="TOML file of TrainConfig settings")
    parser.add_argument("--resume", action="store_true", help="continue out_dir/last.pt")
    parser.add_argument(
        "--snapshot", type=Path, help="only write out_dir/last.pt as fp16 safetensors here"
    )
    parser.add_argument(
        "--render-pool",
        type=int,
        metavar="WORKERS",
        help="first render the scene pool into sample_cache with this many processes",
    )
    for f in fields(TrainConfig):
        kind = f.type if f.type in (int, float, str) else str
        parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind, default=None)
    args = vars(parser.parse_args(argv))
    config_path, resume, snapshot_path, pool_workers = (
        args.pop("config"),
        args.pop("resume"),
        args.pop("snapshot"),
        args.pop("render_pool"),
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    config = load_train_config(config_path, args)
    if snapshot_path is not None:
        step = snapshot(Path(config.out_dir), snapshot_path)
        print(f"wrote {snapshot_path} (step {step})")
        return 0
    if pool_workers is not None:
        rendered = render_pool(config, pool_workers)
        print(f"rendered {rendered} samples into {config.sample_cache}")
    final = train(config, resume=resume)
    print(f"wrote {final}")
    return 0
