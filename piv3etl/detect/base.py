"""The detector interface: RGB uint8 image in, boxes in pixels out. Backends live in ``opencv_dnn``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Detection:
    class_id: int
    label: str
    score: float
    x0: float  # pixels of the image passed in, x0 < x1, y0 < y1
    y0: float
    x1: float
    y1: float


class Detector(Protocol):
    name: str  # e.g. "ssd_mobilenet_v2_coco_2018_03_29"
    sha256: str  # of the model file: recorded with every detection

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        """Detections in ``rgb`` ((H, W, 3) uint8), best first, after class-agnostic NMS."""
        ...


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one (4,) box against (N, 4) boxes, all [x0, y0, x1, y1]."""
    ix0 = np.maximum(box[0], boxes[:, 0])
    iy0 = np.maximum(box[1], boxes[:, 1])
    ix1 = np.minimum(box[2], boxes[:, 2])
    iy1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms_class_agnostic(boxes: np.ndarray, scores: np.ndarray, iou: float, limit: int | None = None) -> np.ndarray:
    """Indices kept by greedy NMS across all classes, best score first.

    Detectors run NMS per class, so one object can come out twice under two labels (a "cup" and a "bowl" on the
    same pixels); this keeps the best-scoring one. Ties keep the lower index (a stable sort).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    scores = np.asarray(scores, np.float64).reshape(-1)
    if boxes.shape[0] != scores.shape[0]:
        raise ValueError(f"{boxes.shape[0]} boxes but {scores.shape[0]} scores")
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    suppressed = np.zeros(len(order), bool)
    for rank, i in enumerate(order):
        if suppressed[rank]:
            continue
        keep.append(int(i))
        if limit is not None and len(keep) >= limit:
            break
        rest = order[rank + 1 :]
        suppressed[rank + 1 :] |= box_iou(boxes[i], boxes[rest]) > iou
    return np.asarray(keep, np.int64)
