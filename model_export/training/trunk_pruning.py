"""Start a slim reference trunk from the teacher's own ResNet-18: each channel group's most
active half (``DistillConfig.start = "teacher"``).

A residual stage's blocks add into one stream, so a stage keeps one set of stream channels for
all its outputs (the stem and ``layer1`` share theirs: ``layer1`` starts with no projection);
each block keeps its own set of inner channels (its first convolution's outputs). A stream
channel's activity is its mean square over the stage's block outputs (post-ReLU; the stem's
too for ``layer1``); an inner channel's is its mean square after ``bn1`` and ReLU times the
squared norm of the weights the block's second convolution reads it with. The student takes
the teacher's convolution and batch-norm tensors at the kept channels, and each stage's key
projection at its kept stream channels.
"""

import torch
from torch import nn

from model_export.reference_trunk import SLIM_WIDTH_DIVISOR, SlimReferenceTrunk
from model_export.resnet import BasicBlock, ResNet18


def pruned_trunk(
    extractor: ResNet18, key_projections: dict[str, nn.Conv2d], images: torch.Tensor
) -> SlimReferenceTrunk:
    """A slim trunk whose tensors are ``extractor``'s at its most active channels.

    Args:
        extractor: the teacher's full-width ResNet-18, through the last attention stage.
        key_projections: attention stage name -> the teacher's 1x1 key convolution (in stage
            order), reading that stage's map.
        images: [M, 3, H, W] RGB in [0, 1] whose activations rank the channels.
    """
    student = SlimReferenceTrunk(
        {name: conv.out_channels for name, conv in key_projections.items()}
    )
    stream, inner = _activity(extractor, images)
    kept_stream = {name: _top_half(score) for name, score in stream.items()}
    with torch.no_grad():
        trunk = student.trunk
        first = kept_stream[extractor.stages[0]]
        trunk.conv1.weight.copy_(extractor.conv1.weight[first])
        _copy_norm(trunk.bn1, extractor.bn1, first)
        kept_in = first
        for name in trunk.stages:
            kept_out = kept_stream[name]
            for index, block in enumerate(getattr(trunk, name)):
                source = getattr(extractor, name)[index]
                kept_inner = _top_half(inner[f"{name}.{index}"])
                _copy_block(block, source, kept_in, kept_inner, kept_out)
                kept_in = kept_out
        for name, conv in key_projections.items():
            student.keys[name].weight.copy_(conv.weight[:, kept_stream[name]])
    return student


@torch.no_grad()
def _activity(
    extractor: ResNet18, images: torch.Tensor
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """(stage -> [C] stream activity, ``<stage>.<block>`` -> [C'] inner activity) on ``images``
    (the module docstring's measures), in eval mode."""
    was_training = extractor.training
    extractor.eval()
    x = extractor.stem(images)
    stream = {}
    inner = {}
    start = _mean_square(x)
    for name in extractor.stages:
        x = extractor.stage_input(name, x)
        score = start if name == "layer1" else 0
        for index, block in enumerate(getattr(extractor, name)):
            hidden = block.relu(block.bn1(block.conv1(x)))
            reads = block.conv2.weight.pow(2).sum(dim=(0, 2, 3))
            inner[f"{name}.{index}"] = _mean_square(hidden) * reads
            x = block(x)
            score = score + _mean_square(x)
        stream[name] = score
    extractor.train(was_training)
    return stream, inner


def _mean_square(x: torch.Tensor) -> torch.Tensor:
    """[M, C, h, w] -> [C]: each channel's mean square."""
    return x.pow(2).mean(dim=(0, 2, 3))


def _top_half(score: torch.Tensor) -> torch.Tensor:
    """Indices (ascending) of the 1/:data:`SLIM_WIDTH_DIVISOR` largest entries of ``score``."""
    count = len(score) // SLIM_WIDTH_DIVISOR
    return torch.topk(score, count).indices.sort().values


def _copy_block(
    student: BasicBlock,
    teacher: BasicBlock,
    kept_in: torch.Tensor,
    kept_inner: torch.Tensor,
    kept_out: torch.Tensor,
) -> None:
    """Copy one block's tensors at the kept input, inner and output channels."""
    student.conv1.weight.copy_(teacher.conv1.weight[kept_inner][:, kept_in])
    _copy_norm(student.bn1, teacher.bn1, kept_inner)
    student.conv2.weight.copy_(teacher.conv2.weight[kept_out][:, kept_inner])
    _copy_norm(student.bn2, teacher.bn2, kept_out)
    if teacher.downsample is not None:
        student.downsample[0].weight.copy_(teacher.downsample[0].weight[kept_out][:, kept_in])
        _copy_norm(student.downsample[1], teacher.downsample[1], kept_out)


def _copy_norm(student: nn.BatchNorm2d, teacher: nn.BatchNorm2d, kept: torch.Tensor) -> None:
    """Copy a batch norm's affine tensors and running statistics at channels ``kept``."""
    for name in ("weight", "bias", "running_mean", "running_var"):
        getattr(student, name).copy_(getattr(teacher, name)[kept])
