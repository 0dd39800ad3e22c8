"""Our own checkpoint format: safetensors with readable parameter names and the config inside.

The safetensors metadata holds ``format`` = ``mvs2d-checkpoint``, ``format_version`` and
``config`` (the :class:`MVS2DConfig` as JSON), so a file alone rebuilds its network.

A *trunk file* (``format`` = ``mvs2d-reference-trunk``, written by
``model_export.training.distill``) holds a slim reference trunk distilled for one checkpoint,
named by its SHA-256 (``teacher_sha256``); :func:`load_checkpoint` joins the two.
"""

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, safe_open, save_file
from torch import nn

from model_export.config import MVS2DConfig
from model_export.mvs2d import MVS2D

FORMAT = "mvs2d-checkpoint"
FORMAT_VERSION = "1"
TRUNK_FORMAT = "mvs2d-reference-trunk"
TRUNK_PREFIX = "reference_trunk."
"""Tensor names in a trunk file: as in the joined network's state."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the network; the message says why."""


def strict_load(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``model`` or raise :class:`CheckpointError` naming every bad entry."""
    _load_fitting(model, state, source, allow_missing=False)


def load_shared_tensors(model: nn.Module, path: str | Path) -> list[str]:
    """Copy every tensor of the checkpoint at ``path`` into ``model``, which may have more (a
    larger variant); returns the names of the tensors that kept their init. Raises
    :class:`CheckpointError` when the checkpoint has a tensor the network lacks or shapes it
    otherwise."""
    state = _read_tensors(path)
    return _load_fitting(model, state, str(path), allow_missing=True)


def _load_fitting(
    model: nn.Module, state: dict[str, torch.Tensor], source: str, allow_missing: bool
) -> list[str]:
    """Load ``state`` into ``model``; returns the names it lacks (an error unless allowed)."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mis_shaped = [
        f"{name} (checkpoint {list(state[name].shape)}, network {list(expected[name].shape)})"
        for name in sorted(set(state) & set(expected))
        if state[name].shape != expected[name].shape
    ]
    problems = [
        f"{label}: {_listing(items)}"
        for label, items in (
            ("missing", [] if allow_missing else missing),
            ("unexpected", unexpected),
            ("wrong shape", mis_shaped),
        )
        if items
    ]
    if problems:
        raise CheckpointError(f"{source} does not fit the network. " + "; ".join(problems))
    loaded = {k: v.to(expected[k].dtype) for k, v in state.items()}
    model.load_state_dict(loaded, strict=not allow_missing)
    return missing


def _read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file, or :class:`CheckpointError`."""
    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as err:
        raise CheckpointError(f"cannot read checkpoint {path}: {err}") from err


def _listing(items: list[str], limit: int = 8) -> str:
    shown = ", ".join(items[:limit])
    return f"{len(items)} ({shown}{', ...' if len(items) > limit else ''})"


def save_checkpoint(
    model: MVS2D,
    path: str | Path,
    dtype: torch.dtype = torch.float32,
    extra: dict[str, str] | None = None,
) -> None:
    """Write ``model``'s state (floating tensors cast to ``dtype``) and config to ``path``."""
    state = {
        name: (t.to(dtype) if t.is_floating_point() else t).contiguous()
        for name, t in model.state_dict().items()
    }
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": json.dumps(asdict(model.config)),
    }
    metadata.update(extra or {})
    save_file(state, str(path), metadata=metadata)


def read_checkpoint_metadata(path: str | Path) -> dict[str, str]:
    """The safetensors metadata of one of our checkpoints (raises :class:`CheckpointError`)."""
    return _metadata_of_format(path, FORMAT, "checkpoint", "an mvs2d checkpoint")


def _metadata_of_format(path: str | Path, file_format: str, kind: str, is_a: str) -> dict[str, str]:
    """The safetensors metadata of ``path`` if its ``format`` is ``file_format``, else
    :class:`CheckpointError` (``kind`` names the file in errors, ``is_a`` what it is not)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except (OSError, SafetensorError) as err:
        raise CheckpointError(f"cannot read {kind} {path}: {err}") from err
    if metadata.get("format") != file_format:
        raise CheckpointError(f"{path} is not {is_a} (metadata format={metadata.get('format')!r})")
    return metadata


def config_from_metadata(metadata: dict[str, str]) -> MVS2DConfig:
    """Rebuild the config stored by :func:`save_checkpoint`."""
    fields = json.loads(metadata["config"])
    for key in ("attention_layers", "training_resolution", "band_layers", "band_offsets"):
        if key in fields:  # the band's fields are absent from checkpoints written before them
            fields[key] = tuple(fields[key])
    return MVS2DConfig(**fields)


def load_checkpoint(path: str | Path, reference_trunk: str | Path | None = None) -> MVS2D:
    """Build the network stored in one of our checkpoints, weights loaded strictly, in eval mode.

    ``reference_trunk``: a trunk file distilled for this very checkpoint (its SHA-256 must
    match, else :class:`CheckpointError`); the network then takes its references' keys from it
    (``reference_trunk = "slim"``) and drops the stages' own key projections."""
    config = config_from_metadata(read_checkpoint_metadata(path))
    state = _read_tensors(path)
    if reference_trunk is not None:
        if config.reference_trunk != "shared":
            raise CheckpointError(f"{path} has its own reference trunk already")
        config = replace(config, reference_trunk="slim")
        state = {k: v for k, v in state.items() if not _is_key_projection(k)}
        state |= read_trunk(reference_trunk, file_digest(path), str(path))
    model = MVS2D(config)
    strict_load(
        model, state, str(path) if reference_trunk is None else f"{path} + {reference_trunk}"
    )
    return model.eval()


def _is_key_projection(name: str) -> bool:
    """Whether ``name`` is an attention stage's key projection (``attention.<stage>.key.*``)."""
    parts = name.split(".")
    return len(parts) == 4 and parts[0] == "attention" and parts[2] == "key"


def read_trunk(path: str | Path, teacher_sha256: str, teacher: str) -> dict[str, torch.Tensor]:
    """The tensors of a trunk file distilled for the checkpoint whose SHA-256 is
    ``teacher_sha256`` (named ``teacher`` in errors), or :class:`CheckpointError`."""
    metadata = read_trunk_metadata(path)
    if metadata.get("teacher_sha256") != teacher_sha256:
        raise CheckpointError(
            f"{path} was distilled for {metadata.get('teacher_file')!r} "
            f"(sha256 {metadata.get('teacher_sha256')}), not for {teacher} (sha256 {teacher_sha256})"
        )
    state = _read_tensors(path)
    stray = sorted(k for k in state if not k.startswith(TRUNK_PREFIX))
    if stray:
        raise CheckpointError(f"{path} holds tensors outside {TRUNK_PREFIX}*: {_listing(stray)}")
    return state


def read_trunk_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of a trunk file (``format`` checked), or :class:`CheckpointError`."""
    return _metadata_of_format(path, TRUNK_FORMAT, "reference trunk", "a reference trunk file")


def file_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
