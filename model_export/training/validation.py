"""Mean depth metrics of a model on a run's fixed validation seeds."""

import torch

from model_export.inputs import network_inputs
from model_export.metrics import depth_metrics, mean_metrics
from model_export.mvs2d import MVS2D
from model_export.training.datasets import validation_dataset
from model_export.training.settings import TrainConfig


@torch.inference_mode()
def validate(model: MVS2D, config: TrainConfig, device: torch.device) -> dict[str, float]:
    """Metric name -> mean over the validation samples (the model's train/eval mode is kept)."""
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
