"""``mvs2d-train``: train MVS2D on synthetic scenes (or fine-tune an original checkpoint).

The paper's recipe: Adam, lr 2e-4, L1 loss on the depth of valid pixels (ground truth inside the
variant's depth range); for variants with the confidence head, the Laplacian loss
|d - gt| / b + log b with b = exp(log_uncertainty) clamped to [min_conf, max_conf]; colour
augmentation shared by the views of a sample. The run state (model, optimiser, step) is saved to
``out_dir/last.pt`` every ``checkpoint_every`` steps, and ``--resume`` continues it exactly: the
sample seeds of step s are fixed (``s * batch_size + j``, modulo ``scene_pool`` if set).
Losses, data waits, validation metrics and each (re)start's device and precision are appended
to ``out_dir/log.jsonl``.

Modules: ``settings`` (TrainConfig), ``precision`` (autocast dtype, CPU probe), ``objective``
(augmentation and loss), ``datasets`` (training, validation, scene pool), ``validation``,
``provenance`` (what a checkpoint's weights are), ``loop`` (train, resume, snapshot), ``cli``.
"""
