"""Load the original MVS2D release's checkpoints (``model.pth``) into our network.

The original registers its attention and decoder modules only through a ``ModuleList`` built from
a dict, so their names are positional (``temp.N.*``); the order is: for each attention stage, its
seven modules, then the eight decoder convolutions. :func:`official_prefix_map` rebuilds that order
from the config and maps every official name prefix onto ours, in one visible table.
"""

from collections.abc import Mapping
from pathlib import Path

import torch

from model_export.checkpoint import CheckpointError, strict_load
from model_export.config import RELEASE_VARIANTS, MVS2DConfig, get_config
from model_export.mvs2d import MVS2D, inverse_depth_range

FIXED_RENAMES: tuple[tuple[str, str], ...] = (
    ("depth_expectation_anchor", "depth_anchors"),
    ("depth_values", "depth_hypotheses"),
    ("base_model2.", "depth_encoder."),
    ("base_model.", "feature_extractor."),
    ("conv_out.conv0.", "unet.stem."),
    ("conv_out.conv_0.0.", "unet.down.0.reduce."),
    ("conv_out.conv_0.1.", "unet.down.0.conv."),
    ("conv_out.conv_1.0.", "unet.down.1.reduce."),
    ("conv_out.conv_1.1.", "unet.down.1.conv."),
    ("conv_out.conv_2.0.", "unet.down.2.reduce."),
    ("conv_out.conv_2.1.", "unet.down.2.conv."),
    ("conv_out.deconv_0.0.", "unet.up.0.conv."),
    ("conv_out.deconv_0.1.", "unet.up.0.bn."),
    ("conv_out.deconv_1.0.", "unet.up.1.conv."),
    ("conv_out.deconv_1.1.", "unet.up.1.bn."),
    ("conv_out.deconv_2.0.", "unet.up.2.conv."),
    ("conv_out.deconv_2.1.", "unet.up.2.bn."),
    ("conv_out.prob.", "unet.head."),
    ("depth_regressor.0.", "depth_regressor.conv."),
    ("depth_regressor.1.", "depth_regressor.bn."),
    ("depth_regressor.3.", "depth_regressor.logits."),
    ("conv_up.0.", "refine.conv1."),
    ("conv_up.1.", "refine.bn1."),
    ("conv_up.3.", "refine.conv2."),
    ("conv_up.5.", "refine.conv3."),
    ("conv_up.7.", "refine.out."),
)
"""Official prefix -> our prefix, for the modules that have names in the original."""

ATTENTION_MODULES: tuple[tuple[str, str], ...] = (
    ("query", "query"),
    ("m_embed", "mask_code"),
    ("key", "key"),
    ("pos_embed", "depth_code"),
    ("linear_out", "value_out"),
    ("linear_out2", "matching_out"),
    ("linear_out3", "encoder_out"),
)
"""Per attention stage, in the original's registration order: official name -> ours."""

DECODER_MODULES: tuple[tuple[tuple[str, int, int], str | None], ...] = (
    (("upconv", 4, 0), "decoder.up4.reduce."),
    (("upconv", 4, 1), "decoder.up4.fuse."),
    (("upconv", 3, 0), "decoder.up3.reduce."),
    (("upconv", 3, 1), "decoder.up3.fuse."),
    (("upconv", 2, 0), "decoder.up2.reduce."),
    (("upconv", 2, 1), "decoder.up2.fuse."),
    (("upconv", 1, 0), "decoder.final."),
    (("upconv", 1, 1), None),
)
"""The decoder convolutions in registration order. ``("upconv", 1, 1)`` is built but never run by
the original forward (it breaks out of its loop first), so it is dropped on load."""


def official_module_keys(config: MVS2DConfig) -> list[tuple[str, ...]]:
    """The original ``self.layers`` keys in order: ``temp.N`` is entry N of this list."""
    keys: list[tuple[str, ...]] = [
        (official, layer) for layer in config.attention_layers for official, _ in ATTENTION_MODULES
    ]
    keys += [tuple(str(part) for part in key) for key, _ in DECODER_MODULES]
    return keys


def official_prefix_map(config: MVS2DConfig) -> list[tuple[str, str | None]]:
    """Every official name prefix of ``config``'s variant and our prefix (None: dropped)."""
    table: list[tuple[str, str | None]] = list(FIXED_RENAMES)
    index = 0
    for layer in config.attention_layers:
        for _, ours in ATTENTION_MODULES:
            table.append((f"temp.{index}.", f"attention.{layer}.{ours}."))
            index += 1
    for _, ours in DECODER_MODULES:
        # ConvBlock.conv (Conv3x3 / Conv1x1) .conv (Conv2d) -> ConvELU.conv (Conv2d)
        table.append((f"temp.{index}.conv.conv.", None if ours is None else f"{ours}conv."))
        index += 1
    return table


def convert_official_state_dict(
    state: Mapping[str, torch.Tensor], config: MVS2DConfig
) -> tuple[dict[str, torch.Tensor], list[str]]:
    """Rename an official state dict to ours.

    Returns:
        (our state dict, official names with no counterpart in the map).
    """
    table = official_prefix_map(config)
    converted: dict[str, torch.Tensor] = {}
    unknown: list[str] = []
    for name, tensor in state.items():
        match = next(
            ((old, new) for old, new in table if name == old or name.startswith(old)), None
        )
        if match is None:
            unknown.append(name)
        elif match[1] is not None:
            converted[match[1] + name[len(match[0]) :]] = tensor
    return converted, unknown


def read_official_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read ``model.pth`` with ``torch.load(weights_only=True)``, unwrapped to a flat state dict."""
    try:
        loaded = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError as err:
        raise CheckpointError(f"checkpoint {path} does not exist") from err
    except Exception as err:  # torch raises many types for truncated or foreign files
        raise CheckpointError(
            f"cannot read checkpoint {path}: {type(err).__name__}: {_load_problem(err)} (read "
            "with torch.load(weights_only=True): tensors and plain containers only)"
        ) from err
    return as_state_dict(loaded, str(path))


def _load_problem(err: Exception) -> str:
    """The line of a ``torch.load`` error that names the problem, without the advice on
    ``weights_only`` that torch adds (loading arbitrary objects is what it must not do here)."""
    text = str(err)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else "no message"


def as_state_dict(loaded: object, source: str) -> dict[str, torch.Tensor]:
    """A flat name -> tensor dict from a loaded object, unwrapping ``{"state_dict": ...}`` or
    ``{"model": ...}`` and a DataParallel ``module.`` prefix; refuses anything else."""
    if isinstance(loaded, Mapping):
        for wrapper in ("state_dict", "model"):
            if isinstance(loaded.get(wrapper), Mapping):
                loaded = loaded[wrapper]
                break
    if not isinstance(loaded, Mapping) or not loaded:
        raise CheckpointError(f"{source} is not a state dict (found {type(loaded).__name__})")
    not_tensors = [
        str(k) for k, v in loaded.items() if not isinstance(k, str) or not torch.is_tensor(v)
    ]
    if not_tensors:
        raise CheckpointError(
            f"{source} is not a state dict: entries that are not tensors: {not_tensors[:8]}"
        )
    if all(k.startswith("module.") for k in loaded):
        return {k[len("module.") :]: v for k, v in loaded.items()}
    return dict(loaded)


def load_official_checkpoint(
    path_or_state_dict: str | Path | Mapping[str, torch.Tensor], variant: str
) -> MVS2D:
    """Our network for ``variant`` with the original release's weights, in eval mode.

    Refuses (with :class:`CheckpointError`) a file that cannot be read, an object that is not a
    state dict, and a state dict with missing, unexpected or mis-shaped entries, or whose depth
    hypotheses do not match the variant's depth range, or a ``variant`` not in the release.
    """
    if variant not in RELEASE_VARIANTS:
        raise CheckpointError(
            f"variant {variant!r} is not one of the original release's {sorted(RELEASE_VARIANTS)}"
        )
    config = get_config(variant)
    if isinstance(path_or_state_dict, str | Path):
        source = str(path_or_state_dict)
        state = read_official_state_dict(path_or_state_dict)
    else:
        source = f"the given state dict for variant {variant!r}"
        state = as_state_dict(path_or_state_dict, source)
    converted, unknown = convert_official_state_dict(state, config)
    model = MVS2D(config)
    if unknown:
        converted.update({f"<official>{name}": state[name] for name in unknown})
    strict_load(model, converted, source)
    _check_depth_range(model, state, source)
    return model.eval()


def _check_depth_range(model: MVS2D, state: Mapping[str, torch.Tensor], source: str) -> None:
    """The checkpoint's own hypotheses must be the variant's (same range, same count)."""
    c = model.config
    ours = inverse_depth_range(c.min_depth, c.max_depth, c.num_hypotheses)
    theirs = state["depth_values"].float()
    if not torch.allclose(ours, theirs, rtol=1e-5):
        raise CheckpointError(
            f"{source}: depth_values span [{theirs.min().item():g}, {theirs.max().item():g}], "
            f"but variant {c.variant!r} expects [{c.min_depth:g}, {c.max_depth:g}]; "
            "is it another variant's checkpoint?"
        )
