"""The training loop: build or resume a run, train, validate, checkpoint, snapshot."""

import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from tqdm import tqdm

from model_export.checkpoint import load_checkpoint, load_shared_tensors, save_checkpoint
from model_export.config import get_config
from model_export.inputs import network_inputs
from model_export.mvs2d import MVS2D
from model_export.official import load_official_checkpoint
from model_export.training.datasets import training_dataset
from model_export.training.objective import colour_augment, depth_loss, pose_augment
from model_export.training.precision import resolve_precision
from model_export.training.provenance import checkpoint_metadata, starting_point
from model_export.training.settings import TrainConfig, learning_rate_at
from model_export.training.validation import validate

log = logging.getLogger("mvs2d.train")


FINAL_MODEL = "model.safetensors"
"""The file in ``out_dir`` that a finished run writes its final weights to."""


def build_initial_model(config: TrainConfig) -> MVS2D:
    """The run's first weights: an original release checkpoint, one of ours (whole, or the part
    a larger variant shares with it: ``init_partial``), or a seeded init."""
    if config.init_official:
        return load_official_checkpoint(config.init_official, config.variant)
    if config.init_checkpoint and not config.init_partial:
        model = load_checkpoint(config.init_checkpoint)
        if model.config.variant != config.variant:
            raise ValueError(
                f"init_checkpoint {config.init_checkpoint} holds variant {model.config.variant!r}, "
                f"but the run's variant is {config.variant!r}: start a {config.variant!r} run "
                "from scratch, from a checkpoint of that variant, or from this one's shared "
                "tensors with init_partial = true"
            )
        return model
    torch.manual_seed(config.seed)
    model = MVS2D(get_config(config.variant, training_resolution=(config.height, config.width)))
    if config.init_partial:
        fresh = load_shared_tensors(model, config.init_checkpoint)
        log.info(
            "init_partial: %d tensors of %s kept their seeded init", len(fresh), config.variant
        )
    return model


class _StepSampler(torch.utils.data.Sampler[int]):
    """Indices from ``first * batch``: step s always sees samples s*batch .. s*batch+batch-1."""

    def __init__(self, first_step: int, steps: int, batch_size: int) -> None:
        self.indices = range(first_step * batch_size, steps * batch_size)

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def train(config: TrainConfig, resume: bool = False, stop_at: int | None = None) -> Path:
    """Run (or resume) training; returns the path of the final safetensors checkpoint.

    ``stop_at``: save the run state after that step and return its path (``last.pt``) instead,
    for a run split over sessions; ``resume`` goes on from there with the same schedule."""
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
    network = torch.compile(model.forward_sampled) if config.compile else model.forward_sampled
    log_file = (out / "log.jsonl").open("a")
    precision = "fp32" if autocast_dtype is None else "bf16"
    log_file.write(
        json.dumps(
            {
                "step": step,
                "start": {"device": str(device), "precision": precision, "compile": config.compile},
            }
        )
        + "\n"
    )
    log.info("training on %s in %s from step %d", device, precision, step)
    progress = tqdm(total=config.steps, initial=step, desc="train", dynamic_ncols=True)
    started, data_wait = time.perf_counter(), 0.0
    fetch_start = time.perf_counter()
    for batch in loader:
        data_wait += time.perf_counter() - fetch_start
        generator = torch.Generator().manual_seed(step)
        images = colour_augment(batch["images"], generator).to(device)
        poses = pose_augment(
            batch["world_to_camera"], config.pose_noise_degrees, config.pose_noise_metres, step
        )
        source, references, intrinsics, ref_from_source = network_inputs(
            images, batch["intrinsics"], poses
        )
        sampling = model.sampling(intrinsics, ref_from_source, tuple(source.shape[-2:]))
        for group in optimizer.param_groups:
            group["lr"] = learning_rate_at(config, step)
        target = batch["depths"][:, :1].to(device)
        with torch.autocast(
            device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None
        ):
            outputs = network(source, references, sampling)
        loss = depth_loss(outputs, target, model, config.depth_loss)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        step += 1
        progress.update(1)
        progress.set_postfix(loss=f"{loss.item():.4f}")
        if step % config.log_every == 0:
            elapsed = time.perf_counter() - started
            record = {
                "step": step,
                "loss": loss.item(),
                "lr": optimizer.param_groups[0]["lr"],
                "seconds": elapsed,
                "data_wait": data_wait,
            }
            log_file.write(json.dumps(record) + "\n")
            log_file.flush()
        if step % config.checkpoint_every == 0 or step in (config.steps, stop_at):
            _save_state(state_path, model, optimizer, step, start)
        if step == stop_at:
            log.info("stopped at step %d as asked; resume to go on", step)
            progress.close()
            return state_path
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
    final = out / FINAL_MODEL
    save_checkpoint(model.cpu().eval(), final, extra=checkpoint_metadata(config, step, start))
    return final


def _one_thread(_worker: int) -> None:
    torch.set_num_threads(1)


def snapshot(out_dir: Path, path: Path, dtype: torch.dtype = torch.float16) -> int:
    """Write the run's latest state (``out_dir/last.pt``) as a safetensors checkpoint; returns its step."""
    config = TrainConfig(**json.loads((out_dir / "config.json").read_text()))
    state = torch.load(out_dir / "last.pt", map_location="cpu", weights_only=True)
    model = build_initial_model(
        replace(config, init_official="", init_checkpoint="", init_partial=False)
    )
    model.load_state_dict(state["model"])
    step = int(state["step"])
    start = state["started_from"] if "started_from" in state else starting_point(config)
    save_checkpoint(model.eval(), path, dtype=dtype, extra=checkpoint_metadata(config, step, start))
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
