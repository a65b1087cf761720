"""Inference: a trained model (``.pt`` or ``.onnx``) labels a prepared scan, point by point.

``Prelabeler(path).predict(prepared)`` runs the whole scan (padded so H and W divide by 16),
takes the best class per pixel, then labels every point, hidden ones included, with the KNN
step. onnxruntime is the default backend; a ``.pt`` model is exported to ONNX in memory first,
so the app and the batch runner run the same graph whichever file they were given.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import numpy.typing as npt
import torch

from ..core.atomic import atomic_write_bytes
from ..core.errors import AnnotatorError, file_error
from ..prepared import PreparedScan
from ._channels import INPUT_CONFIGS, channel_images, pad_to_16
from ._checkpoint import ModelSpec, load_model
from ._knn import knn_labels

METADATA_KEY = "annotator_prelabel"  # ONNX metadata entry holding the ModelSpec as JSON
Backend = Literal["onnx", "torch"]


class _Logits(torch.nn.Module):
    """The network without the reflectivity output, for export."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


def onnx_bytes(model: torch.nn.Module, spec: ModelSpec) -> bytes:
    """The network as ONNX (input ``input`` (B, C, H, W), output ``logits``; batch, height and
    width dynamic), with the spec in the model's metadata."""
    import onnx

    was_training = model.training
    wrapper = _Logits(model.cpu()).eval()  # the exporter restores the wrapper's mode on every child afterwards
    dummy = torch.zeros(1, spec.in_channels, 64, 512)
    buf = io.BytesIO()
    torch.onnx.export(wrapper, (dummy,), buf, dynamo=False, input_names=["input"], output_names=["logits"],
                      dynamic_axes={"input": {0: "batch", 2: "height", 3: "width"},
                                    "logits": {0: "batch", 2: "height", 3: "width"}},
                      opset_version=17)
    model.train(was_training)
    proto = onnx.load_from_string(buf.getvalue())
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(spec.to_dict())
    return proto.SerializeToString()


def export_onnx(model_path: str | Path, out: str | Path) -> Path:
    """Write the ``.pt`` model at ``model_path`` as ONNX to ``out`` (atomic)."""
    model, spec, _ = load_model(model_path)
    return atomic_write_bytes(out, onnx_bytes(model, spec))


def predict_image_labels(logits: npt.NDArray[np.float32], shape: tuple[int, int]) -> npt.NDArray[np.int64]:
    """(H, W) best class per pixel of (1, C, H', W') logits, the padding cut off; never the ignored 0."""
    h, w = shape
    scores = logits[0, 1:, :h, :w]
    return scores.argmax(axis=0).astype(np.int64) + 1


class Prelabeler:
    """A trained SalsaNext that labels scans.

    Args:
        path: a checkpoint ``.pt`` (ours or official) or an ``.onnx`` export.
        backend: ``"onnx"`` (default: onnxruntime) or ``"torch"`` (eager; ``.pt`` only).
        threads: intra-op threads of the backend (1 keeps the app responsive).
    """

    def __init__(self, path: str | Path, *, backend: Backend = "onnx", threads: int = 1) -> None:
        self.path = Path(path)
        if backend not in ("onnx", "torch"):
            raise AnnotatorError(f"unknown prelabel backend {backend!r}: use onnx or torch")
        self.backend = backend
        self.threads = threads
        self._torch: Optional[torch.nn.Module] = None
        self._session = None
        if self.path.suffix.lower() == ".onnx":
            if backend == "torch":
                raise file_error(self.path, "an ONNX model runs with the onnx backend only")
            self._session = self._open_session(self.path.read_bytes() if self.path.is_file() else None)
            self.spec = self._spec_from_session()
        else:
            model, self.spec, _ = load_model(self.path)
            if backend == "torch":
                self._torch = model
            else:
                self._session = self._open_session(onnx_bytes(model, self.spec))

    def _open_session(self, data: Optional[bytes]):
        import onnxruntime as ort

        if data is None:
            raise file_error(self.path, "no such model file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        try:
            return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            raise file_error(self.path, f"not a loadable ONNX model: {str(exc).splitlines()[0]}") from None

    def _spec_from_session(self) -> ModelSpec:
        meta = self._session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in meta:
            raise file_error(self.path, "ONNX file lacks the prelabel metadata (export it with `annotator export-onnx`)")
        try:
            return ModelSpec.from_dict(json.loads(meta[METADATA_KEY]))
        except (ValueError, KeyError, TypeError) as exc:
            raise file_error(self.path, f"prelabel metadata is damaged: {exc}") from None

    @property
    def channels(self) -> tuple[str, ...]:
        return INPUT_CONFIGS[self.spec.config]

    def logits(self, inputs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """(1, C, H, W) logits of normalised, padded (1, in_channels, H, W) inputs."""
        if self._session is not None:
            return self._session.run(["logits"], {"input": inputs})[0]
        torch.set_num_threads(self.threads)
        with torch.inference_mode():
            return self._torch(torch.from_numpy(inputs)).numpy()

    def inputs(self, prepared: PreparedScan) -> npt.NDArray[np.float32]:
        """(1, in_channels, H', W') network input of a scan: z-scored, padded to multiples of 16."""
        raw = channel_images(prepared, self.channels)
        return pad_to_16(self.spec.normalization.apply(raw))[None]

    def predict_training_ids(self, prepared: PreparedScan) -> npt.NDArray[np.int64]:
        """(N,) training ids of every point (0 for points without a pixel)."""
        return self._predict(prepared)[0]

    def _predict(self, prepared: PreparedScan) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
        proj = prepared.projection
        logits = self.logits(self.inputs(prepared))
        image = predict_image_labels(logits, proj.shape)
        train = knn_labels(proj.range_image, image, proj.pixel_row, proj.pixel_col, prepared.ranges,
                           self.spec.num_classes)
        z = logits[0, :, : proj.shape[0], : proj.shape[1]].astype(np.float64)
        z = np.exp(z - z.max(axis=0))
        top = (z[1:].max(axis=0) / z.sum(axis=0)).astype(np.float32)  # softmax probability of the class chosen (never 0)
        confidence = np.zeros(len(train), np.float32)
        ok = proj.pixel_row >= 0
        confidence[ok] = top[proj.pixel_row[ok], proj.pixel_col[ok]]
        return train, confidence

    def predict_with_confidence(self, prepared: PreparedScan) -> tuple[npt.NDArray[np.uint32], npt.NDArray[np.float32]]:
        """(N,) raw label ids and (N,) the softmax probability of the class at each point's pixel."""
        train, confidence = self._predict(prepared)
        return self._raw(train), confidence

    def predict(self, prepared: PreparedScan) -> npt.NDArray[np.uint32]:
        """(N,) raw semantic label ids per point in file order (0 for invalid points)."""
        return self._raw(self.predict_training_ids(prepared))

    def _raw(self, train: npt.NDArray[np.int64]) -> npt.NDArray[np.uint32]:
        inv = np.zeros(self.spec.num_classes, np.uint32)
        for t, raw in self.spec.learning_map_inv.items():
            if 0 <= t < self.spec.num_classes:
                inv[t] = raw
        return inv[train]
