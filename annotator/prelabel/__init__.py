"""Pre-labels from SalsaNext trained on the user's own labels (the reflectivity paper's network).

- ``SalsaNext`` (official module names, ``width`` option, learned-reflectivity head);
- ``INPUT_CONFIGS``: the paper's inputs ``rxyzi``, ``rxyzn``, ``rxyzirn``, ``rxyzi_gau``;
- ``train`` / ``TrainConfig``: crops, augmentations, weighted CE + Lovasz, resumable checkpoints
  (``resolve_device``: the torch device for "auto", "cpu" or "cuda");
- ``Prelabeler(path).predict(prepared)``: per-point raw label ids (onnxruntime by default);
- ``export_onnx``, ``load_model``, ``load_weights`` (official ``module.`` checkpoints too);
  ``official_checkpoint``: a checkpoint as the official SalsaNext code loads it;
- ``knn_labels``: RangeNet++ KNN post-processing, so points hidden by the projection get labels.
"""

from ._channels import INPUT_CONFIGS, Normalization, channel_images
from ._checkpoint import (ModelSpec, load_model, load_weights, official_checkpoint, official_state_dict, read_checkpoint,
                          save_checkpoint, spec_of)
from ._knn import knn_labels
from ._loss import class_gaussian_nll, class_weights, lovasz_softmax, segmentation_loss
from ._model import ResBlock, ResContextBlock, SalsaNext, UpBlock, count_parameters
from ._predict import Prelabeler, export_onnx, onnx_bytes
from ._train import (LabelledFrame, TrainConfig, evaluate, labelled_frames, resolve_device, split_frames, train,
                     train_dataset)

__all__ = [
    "INPUT_CONFIGS", "ModelSpec", "Normalization", "Prelabeler", "ResBlock", "ResContextBlock", "SalsaNext",
    "UpBlock", "channel_images", "class_gaussian_nll", "class_weights", "count_parameters", "export_onnx",
    "knn_labels", "load_model", "load_weights", "lovasz_softmax", "official_checkpoint", "official_state_dict", "onnx_bytes",
    "read_checkpoint", "save_checkpoint", "segmentation_loss", "spec_of",
    "LabelledFrame", "TrainConfig", "evaluate", "labelled_frames", "resolve_device", "split_frames", "train",
    "train_dataset",
]
