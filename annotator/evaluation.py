"""Semantic segmentation metrics, SemanticKITTI protocol: confusion over training ids, class 0 ignored."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .core.ontology import Ontology


@dataclass
class Confusion:
    """Accumulated confusion matrix (rows: ground truth, columns: prediction) over training ids."""

    ontology: Ontology
    matrix: npt.NDArray[np.int64]

    @classmethod
    def empty(cls, ontology: Ontology) -> "Confusion":
        c = ontology.num_training_classes
        return cls(ontology, np.zeros((c, c), dtype=np.int64))

    def add(self, pred_raw: npt.ArrayLike, gt_raw: npt.ArrayLike) -> "Confusion":
        """Add one scan: raw semantic ids (or packed labels) of prediction and ground truth, (N,)."""
        pred = self.ontology.to_training(pred_raw)
        gt = self.ontology.to_training(gt_raw)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction has {pred.shape[0]} points, ground truth {gt.shape[0]}")
        c = self.matrix.shape[0]
        self.matrix += np.bincount(gt.astype(np.int64) * c + pred, minlength=c * c).reshape(c, c)
        return self

    def iou(self) -> npt.NDArray[np.float64]:
        """Per-class IoU (C,), NaN for classes absent from both prediction and ground truth.

        Points whose ground truth is ignored do not count; predictions of an ignored class on
        a labelled point count as false negatives (the SemanticKITTI protocol).
        """
        m = self.matrix.copy()
        ignore = list(self.ontology.ignore_training_ids)
        m[ignore, :] = 0  # ground truth ignored
        tp = np.diag(m).astype(np.float64)
        fp = m.sum(axis=0) - np.diag(m)
        fn = m.sum(axis=1) - np.diag(m)
        denom = tp + fp + fn
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(denom > 0, tp / denom, np.nan)
        iou[ignore] = np.nan
        return iou

    def miou(self) -> float:
        """Mean IoU over the classes present (NaN-skipping), ignored classes excluded."""
        iou = self.iou()
        return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")

    def official(self) -> dict:
        """The semantic-kitti-api evaluator's numbers (``iouEval``): per-class IoU with 1e-15 in
        the union, mIoU over every non-ignored class (absent ones count 0), and its accuracy,
        which leaves out labelled points predicted as an ignored class."""
        m = self.matrix.astype(np.float64)
        ignore = list(self.ontology.ignore_training_ids)
        include = np.array([c for c in range(m.shape[0]) if c not in ignore], dtype=np.int64)
        m[ignore, :] = 0  # points whose ground truth is ignored
        tp = np.diag(m).copy()
        fp = m.sum(axis=0) - tp
        fn = m.sum(axis=1) - tp
        iou = tp / (tp + fp + fn + 1e-15)
        accuracy = tp.sum() / (tp[include].sum() + fp[include].sum() + 1e-15)
        return {"iou": iou, "miou": float(iou[include].mean()) if include.size else float("nan"),
                "accuracy": float(accuracy)}

    def accuracy(self) -> float:
        m = self.matrix.copy()
        m[list(self.ontology.ignore_training_ids), :] = 0
        total = m.sum()
        return float(np.trace(m) / total) if total else float("nan")

    def to_dict(self) -> dict:
        iou = self.iou()
        official = self.official()
        return {
            "ontology": self.ontology.name,
            "miou": self.miou(),
            "accuracy": self.accuracy(),
            "miou_official": official["miou"],
            "accuracy_official": official["accuracy"],
            "points": int(self.matrix[1:, :].sum()),
            "iou": {self.ontology.training_name(i): (None if np.isnan(v) else float(v))
                    for i, v in enumerate(iou) if i not in self.ontology.ignore_training_ids},
        }
