"""A tiny ONNX "detector" with exactly known output, built with onnx.helper (no training, no download).

For a (1, 3, S, S) input it returns rows ``[image_id, class_id, score, x0, y0, x1, y1]``:
- cat (17), score 0.9, box (0.1, 0.1, 0.5, 0.5), in every image;
- dog (18), score 0.85, box (0.11, 0.11, 0.5, 0.5): the same object under another label, which class-agnostic NMS
  must remove (IoU 0.95 with the cat);
- bird (16), score 0.3: below the score threshold;
- person (1), score = the mean of the red channel, box (0.2, 0.2, 0.6, 0.6): present only in reddish images.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_known_detector(path: Path, size: int = 32) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    fixed = np.array(
        [[0, 17, 0.9, 0.1, 0.1, 0.5, 0.5], [0, 18, 0.85, 0.11, 0.11, 0.5, 0.5], [0, 16, 0.3, 0.6, 0.6, 0.9, 0.9]],
        np.float32,
    )
    inits = [
        numpy_helper.from_array(fixed, "fixed"),
        numpy_helper.from_array(np.array([[0, 1]], np.float32), "head"),
        numpy_helper.from_array(np.array([[0.2, 0.2, 0.6, 0.6]], np.float32), "box"),
        numpy_helper.from_array(np.array([0], np.int64), "s0"),
        numpy_helper.from_array(np.array([1], np.int64), "s1"),
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
        numpy_helper.from_array(np.array([1, 1], np.int64), "shape11"),
        numpy_helper.from_array(np.array([1, 1, 4, 7], np.int64), "out_shape"),
    ]
    nodes = [
        helper.make_node("Slice", ["image", "s0", "s1", "axis1"], ["red"]),
        helper.make_node("ReduceMean", ["red"], ["red_mean"], keepdims=1),  # (1, 1, 1, 1)
        helper.make_node("Reshape", ["red_mean", "shape11"], ["score"]),
        helper.make_node("Concat", ["head", "score", "box"], ["person"], axis=1),
        helper.make_node("Concat", ["fixed", "person"], ["rows"], axis=0),
        helper.make_node("Reshape", ["rows", "out_shape"], ["detections"]),
    ]
    graph = helper.make_graph(
        nodes,
        "known_detector",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("detections", TensorProto.FLOAT, [1, 1, 4, 7])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path
