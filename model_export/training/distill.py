"""Distil a network's reference keys into a slim trunk of their own (``reference_trunk = "slim"``).

Only the references' keys change; the source's path (queries, encoders, decoder) keeps the
teacher's weights, frozen. Two phases, on rendered scenes, the teacher run beside the student:

1. ``key_steps`` of key regression: the student's keys against the teacher's, each stage's error
   weighed by the teacher's query second moments (E[q q^T] on the pool's first images), so
   that the loss is the squared error of the dot products the attention takes, relative to
   their size.
2. ``attention_steps`` of attention matching: per stage, the KL divergence from the teacher's
   softmax over hypotheses to the student's, through the same queries and epipolar grids, plus
   ``key_weight`` x the phase-1 loss.

The result is a *trunk file*: the student's tensors and, in its metadata, the SHA-256 of the
teacher checkpoint it was distilled for (keys from another teacher's queries mean nothing);
:func:`model_export.checkpoint.load_checkpoint` joins the two.

The student starts from seeded random tensors, or from the teacher's own ResNet-18 at its most
active half of each channel group (``start = "teacher"``: closer to the teacher after the same
steps). A run may instead start from a trunk file distilled for the same teacher
(``init_trunk``), to go on with other settings (a lower rate, another resolution: usually
``key_steps = 0``); the trunk it writes records the one it started from, and that one's own
record, in ``init_trunk``.
"""

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file

from model_export.checkpoint import (
    TRUNK_FORMAT,
    TRUNK_PREFIX,
    file_digest,
    load_checkpoint,
    read_trunk,
    read_trunk_metadata,
)
from model_export.data.synthetic import SampleCache, SyntheticDataset, fill_cache
from model_export.inputs import network_inputs
from model_export.mvs2d import MVS2D
from model_export.reference_trunk import SlimReferenceTrunk
from model_export.training.objective import colour_augment
from model_export.training.trunk_pruning import pruned_trunk

log = logging.getLogger(__name__)

QUERY_MOMENT_SAMPLES = 32
"""Pool samples whose source queries give the phase-1 weights (and whose views rank the
teacher's channels for ``start = "teacher"``)."""
SEED_OFFSET = 20_000
"""Distillation scenes' seeds start here (training runs use ``seed * 10_000_000``)."""
STARTS = ("random", "teacher")
"""The values of ``DistillConfig.start``."""


@dataclass(frozen=True)
class DistillConfig:
    """How a slim reference trunk is distilled."""

    scenes: int = 1200
    """Rendered scenes in the pool (``views`` each), drawn with replacement."""
    height: int = 256
    width: int = 320
    views: int = 3
    batch_size: int = 4
    """Scenes per step (phase 1 regresses the keys of all their views)."""
    key_steps: int = 600
    attention_steps: int = 2400
    key_learning_rate: float = 2e-3
    attention_learning_rate: float = 1e-3
    warmup_steps: int = 50
    """Linear warm-up at the start of each phase, then cosine decay to 0."""
    key_weight: float = 0.1
    """Weight of the key regression in phase 2."""
    start: str = "random"
    """The student's first tensors: ``random`` (seeded) or ``teacher`` (the teacher's ResNet-18
    at its most active channels: :mod:`model_export.training.trunk_pruning`)."""
    seed: int = 0

    def __post_init__(self) -> None:
        at_least_one = ("scenes", "batch_size", "warmup_steps")
        low = [f"{name}={getattr(self, name)}" for name in at_least_one if getattr(self, name) < 1]
        low += [
            f"{n}={getattr(self, n)}"
            for n in ("key_steps", "attention_steps")
            if getattr(self, n) < 0
        ]
        if low:
            raise ValueError(f"need scenes, batch_size, warmup_steps >= 1 and steps >= 0: {low}")
        if self.views < 2:
            raise ValueError(f"views must be >= 2 (a source and references), got {self.views}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}, got {self.start!r}")
        if self.height % 32 or self.width % 32:
            raise ValueError(
                f"height and width must be multiples of 32, got {self.height}x{self.width}"
            )

    @property
    def steps(self) -> int:
        return self.key_steps + self.attention_steps


def learning_rate_at(config: DistillConfig, step: int) -> float:
    """The rate of (0-based, over both phases) ``step``: warm-up then cosine within its phase."""
    in_key_phase = step < config.key_steps
    peak = config.key_learning_rate if in_key_phase else config.attention_learning_rate
    span = config.key_steps if in_key_phase else config.attention_steps
    local = step if in_key_phase else step - config.key_steps
    warm = min(1.0, (local + 1) / config.warmup_steps)
    return peak * warm * 0.5 * (1 + math.cos(math.pi * local / span))


def distillation_pool(config: DistillConfig, cache_dir: Path, workers: int) -> SyntheticDataset:
    """The pool of rendered scenes (rendered into ``cache_dir`` first where missing)."""
    dataset = SyntheticDataset(
        "train",
        config.scenes,
        config.views,
        (config.height, config.width),
        offset=SEED_OFFSET + config.seed * config.scenes,
        cache=SampleCache(cache_dir),
    )
    fill_cache([dataset], workers)
    return dataset


def _batch(
    pool: SyntheticDataset, indices: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(source [B,3,H,W], references [B,V-1,3,H,W], intrinsics, ref_from_source) of the pool's
    samples ``indices``, colour-augmented."""
    samples = [pool[int(i)] for i in indices]
    images = colour_augment(torch.stack([s["images"] for s in samples]), generator)
    return network_inputs(
        images,
        torch.stack([s["intrinsics"] for s in samples]),
        torch.stack([s["world_to_camera"] for s in samples]),
    )


class KeyTargets:
    """What the student is measured against: the frozen teacher's queries, keys and attention."""

    def __init__(self, teacher: MVS2D, pool: SyntheticDataset) -> None:
        self.teacher = teacher.eval()
        for parameter in teacher.parameters():
            parameter.requires_grad_(False)
        self.stages = tuple(teacher.attention)
        self.weights = self._query_weights(pool)
        """stage -> L [c, c] with L L^T = E[q q^T] of the queries."""

    @torch.no_grad()
    def _query_weights(self, pool: SyntheticDataset) -> dict[str, torch.Tensor]:
        moments = {stage: 0.0 for stage in self.stages}
        count = min(QUERY_MOMENT_SAMPLES, len(pool))
        for index in range(count):
            queries = self.queries(pool[index]["images"])
            for stage, q in queries.items():
                flat = q.permute(0, 2, 3, 1).reshape(-1, q.shape[1])
                moments[stage] = moments[stage] + flat.T @ flat / len(flat) / count
        return {stage: _square_root(m) for stage, m in moments.items()}

    def queries(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """Queries [M, c, h, w] per stage of images [M, 3, H, W] taken as sources."""
        maps = self.teacher.matching_maps(images)
        return {s: self.teacher.attention[s].query(maps[s]) for s in self.stages}

    def key_loss(self, stage: str, keys: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Squared error of the dot products keys [..., c, h, w] give with the queries against
        the teacher's keys', over their own size (E over queries, through ``weights``)."""
        weight = self.weights[stage]
        error = (keys - target).movedim(-3, -1) @ weight
        size = target.movedim(-3, -1) @ weight
        return error.pow(2).sum(-1).mean() / size.pow(2).sum(-1).mean()

    def log_attention(
        self, stage: str, query: torch.Tensor, keys: torch.Tensor, grid: torch.Tensor
    ) -> torch.Tensor:
        """Log-softmax over hypotheses [B, N, D, h, w] of one stage's attention."""
        return self.teacher.attention[stage].matching_logits(query, keys, grid).log_softmax(dim=2)


def _square_root(moments: torch.Tensor) -> torch.Tensor:
    """L with L L^T = ``moments`` (symmetric, positive semi-definite; rounding's negative
    eigenvalues taken as 0)."""
    values, vectors = torch.linalg.eigh(moments)
    return vectors * values.clamp(min=0).sqrt()


def step_losses(
    targets: KeyTargets,
    student: SlimReferenceTrunk,
    batch: tuple[torch.Tensor, ...],
    attention_phase: bool,
) -> dict[str, torch.Tensor]:
    """Per stage, ``key_<stage>`` (phase 1's loss) and, in phase 2, ``kl_<stage>`` (nats per
    pixel and reference)."""
    source, references, intrinsics, ref_from_source = batch
    teacher = targets.teacher
    if not attention_phase:  # every view's keys
        views = torch.cat([source.unsqueeze(1), references], dim=1)
        with torch.no_grad():
            target = teacher.reference_keys(views)
        keys = student(views.flatten(0, 1))
        return {
            f"key_{s}": targets.key_loss(s, keys[s], target[s].flatten(0, 1))
            for s in targets.stages
        }
    with torch.no_grad():
        sampling = teacher.sampling(intrinsics, ref_from_source, tuple(source.shape[-2:]))
        queries = targets.queries(source)
        target = teacher.reference_keys(references)
        grids = dict(zip(targets.stages, sampling[::2], strict=True))
        target_attention = {
            s: targets.log_attention(s, queries[s], target[s], grids[s]) for s in targets.stages
        }
    batch_size, count = references.shape[:2]
    keys = student(references.flatten(0, 1))
    losses = {}
    for s in targets.stages:
        stage_keys = keys[s].reshape(batch_size, count, *keys[s].shape[1:])
        log_p = targets.log_attention(s, queries[s], stage_keys, grids[s])
        teacher_p = target_attention[s]
        losses[f"kl_{s}"] = (teacher_p.exp() * (teacher_p - log_p)).sum(dim=2).mean()
        losses[f"key_{s}"] = targets.key_loss(s, stage_keys, target[s])
    return losses


def total_loss(losses: dict[str, torch.Tensor], config: DistillConfig) -> torch.Tensor:
    """Phase 1: the mean key loss; phase 2: the mean KL + ``key_weight`` x the mean key loss."""
    keys = [v for k, v in losses.items() if k.startswith("key_")]
    kls = [v for k, v in losses.items() if k.startswith("kl_")]
    key_term = sum(keys) / len(keys)
    return sum(kls) / len(kls) + config.key_weight * key_term if kls else key_term


def distill(
    teacher_path: Path,
    config: DistillConfig,
    run_dir: Path,
    out: Path,
    workers: int = 2,
    resume: bool = False,
    init_trunk: Path | None = None,
) -> Path:
    """Distil ``teacher_path``'s reference keys; writes the trunk file ``out`` (fp16) and returns
    it. ``run_dir`` holds the scene pool (``pool/``), ``config.json`` (the settings and the
    SHA-256 of ``init_trunk``) and the run state ``last.pt`` (every 100 steps; ``resume`` goes
    on from it). ``init_trunk``: a trunk file for the same teacher that the student starts
    from (else it starts as ``config.start`` says; only ``random`` goes with a trunk file)."""
    if init_trunk is not None and config.start != "random":
        raise ValueError(f"start={config.start!r} and an init trunk exclude each other")
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path, config_path = run_dir / "last.pt", run_dir / "config.json"
    init_state, init_record = {}, None
    if init_trunk is not None:
        init_state = read_trunk(init_trunk, file_digest(teacher_path), str(teacher_path))
        init_record = _trunk_record(init_trunk)
    init_sha256 = None if init_record is None else init_record["sha256"]
    record = asdict(config) | {"init_trunk_sha256": init_sha256}
    if resume:
        saved = json.loads(config_path.read_text())
        if saved != record:
            raise ValueError(f"{config_path} holds other settings: {saved}")
    config_path.write_text(json.dumps(record, indent=1))
    teacher = load_checkpoint(teacher_path).float()
    if teacher.reference_trunk is not None or not teacher.config.attention_layers:
        raise ValueError(f"{teacher_path}: the teacher needs attention and its references' keys")
    pool = distillation_pool(config, run_dir / "pool", workers)
    targets = KeyTargets(teacher, pool)
    generator = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    student = _first_student(teacher, pool, config).train()
    if init_trunk is not None:
        student.load_state_dict(
            {k.removeprefix(TRUNK_PREFIX): v.float() for k, v in init_state.items()}
        )
    optimizer = torch.optim.Adam(student.parameters(), lr=config.key_learning_rate)
    start = 0
    if resume and state_path.exists():
        state = torch.load(state_path, weights_only=False)
        student.load_state_dict(state["student"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        start = state["step"]
    for step in range(start, config.steps):
        attention_phase = step >= config.key_steps
        if step == config.key_steps:  # a fresh optimiser for the second phase
            optimizer = torch.optim.Adam(student.parameters())
        for group in optimizer.param_groups:
            group["lr"] = learning_rate_at(config, step)
        indices = torch.randint(len(pool), (config.batch_size,), generator=generator)
        losses = step_losses(targets, student, _batch(pool, indices, generator), attention_phase)
        optimizer.zero_grad()
        total_loss(losses, config).backward()
        optimizer.step()
        if (step + 1) % 25 == 0:
            log.info("step %d %s", step + 1, " ".join(f"{k} {v:.4f}" for k, v in losses.items()))
        if (step + 1) % 100 == 0 or step + 1 == config.steps:
            _save_state(state_path, student, optimizer, generator, step + 1)
    write_trunk(student, teacher_path, config, out, init_record)
    return out


def _first_student(
    teacher: MVS2D, pool: SyntheticDataset, config: DistillConfig
) -> SlimReferenceTrunk:
    """The student before its first step, as ``config.start`` says (the teacher's channels
    ranked on every view of the pool's first :data:`QUERY_MOMENT_SAMPLES` samples)."""
    if config.start == "random":
        return SlimReferenceTrunk({s: teacher.attention[s].key_channels for s in teacher.attention})
    count = min(QUERY_MOMENT_SAMPLES, len(pool))
    images = torch.cat([pool[index]["images"] for index in range(count)])
    keys = {s: teacher.attention[s].key for s in teacher.attention}
    return pruned_trunk(teacher.feature_extractor, keys, images)


def _save_state(
    path: Path,
    student: SlimReferenceTrunk,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    step: int,
) -> None:
    """Atomically write the run state (a crash mid-write leaves the previous one)."""
    temporary = path.with_suffix(".tmp")
    torch.save(
        {
            "student": student.state_dict(),
            "optimizer": optimizer.state_dict(),
            "generator": generator.get_state(),
            "step": step,
        },
        temporary,
    )
    temporary.replace(path)


def write_trunk(
    student: SlimReferenceTrunk,
    teacher_path: Path,
    config: DistillConfig,
    out: Path,
    init_record: dict | None = None,
) -> None:
    """The trunk file: the student's tensors in fp16 as ``reference_trunk.*``; metadata:
    ``format``, ``teacher_sha256``, ``teacher_file`` (its name), ``distillation`` (the
    settings as JSON) and, for a run that started from a trunk file, ``init_trunk``
    (``init_record``, that file's :func:`_trunk_record`, as JSON)."""
    state = {
        TRUNK_PREFIX + name: (t.half() if t.is_floating_point() else t).contiguous()
        for name, t in student.state_dict().items()
    }
    metadata = {
        "format": TRUNK_FORMAT,
        "teacher_sha256": file_digest(teacher_path),
        "teacher_file": Path(teacher_path).name,
        "distillation": json.dumps(asdict(config)),
    }
    if init_record is not None:
        metadata["init_trunk"] = json.dumps(init_record)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(out), metadata=metadata)


def _trunk_record(path: Path) -> dict:
    """What a trunk file's successor records of it: ``file``, ``sha256``, ``distillation`` and,
    where it has one, its own ``init_trunk`` (nested)."""
    metadata = read_trunk_metadata(path)
    record = {
        "file": path.name,
        "sha256": file_digest(path),
        "distillation": json.loads(metadata["distillation"]),
    }
    if "init_trunk" in metadata:
        record["init_trunk"] = json.loads(metadata["init_trunk"])
    return record
