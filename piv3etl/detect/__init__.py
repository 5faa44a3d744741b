"""Object detection for the statistics flow: an interface (``base``) and OpenCV DNN backends (``opencv_dnn``)."""

from piv3etl.detect.base import Detection, Detector, nms_class_agnostic
from piv3etl.detect.opencv_dnn import load_detector, packaged_model

__all__ = ["Detection", "Detector", "load_detector", "nms_class_agnostic", "packaged_model"]
