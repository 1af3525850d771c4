"""Tiny real ONNX models for the detector tests, written in the ONNX protobuf wire format.

No ``onnx`` package is needed (the Jetson pins have none): the few message
types a small graph uses (``ModelProto``, ``GraphProto``, ``NodeProto``,
``TensorProto``, ``ValueInfoProto``) are encoded by hand with their field
numbers from ``onnx.proto``. ONNX Runtime loads and runs the result like any
exported model.

``constant_boxes_model`` outputs fixed rows in one of the YOLO layouts,
broadcast over the batch, with the first value (cx or x1) of every row
shifted by ``shift_px`` x the mean of each input image (0..1): images of
different brightness in one batch get boxes at different places, which
shows that the batch is run and decoded image by image.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FLOAT, INT32, INT64 = 1, 6, 7
_ATTR_INT, _ATTR_INTS = 2, 7
_OPSET = 13  # ONNX Runtime 1.18 (the Jetson pins) and newer run it
_IR_VERSION = 7


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint((field << 3) | wire)


def _int(field: int, value: int) -> bytes:
    return _key(field, 0) + _varint(value)


def _bytes(field: int, value: bytes | str) -> bytes:
    data = value.encode() if isinstance(value, str) else value
    return _key(field, 2) + _varint(len(data)) + data


def tensor(name: str, array: npt.NDArray[np.generic]) -> bytes:
    """TensorProto: dims (1), data_type (2), name (8), raw_data (9)."""
    kinds = {np.dtype(np.float32): FLOAT, np.dtype(np.int64): INT64, np.dtype(np.int32): INT32}
    out = b"".join(_int(1, d) for d in array.shape)
    out += _int(2, kinds[array.dtype]) + _bytes(8, name) + _bytes(9, np.ascontiguousarray(array).tobytes())
    return out


def value_info(name: str, elem_type: int, dims: Sequence[int | str]) -> bytes:
    """ValueInfoProto: name (1), type (2) = TypeProto.tensor_type (1) = elem_type (1), shape (2)."""
    shape = b"".join(_bytes(1, _int(1, d) if isinstance(d, int) else _bytes(2, d)) for d in dims)
    tensor_type = _int(1, elem_type) + _bytes(2, shape)
    return _bytes(1, name) + _bytes(2, _bytes(1, tensor_type))


def node(op: str, inputs: Sequence[str], outputs: Sequence[str], **attrs: int | Sequence[int]) -> bytes:
    """NodeProto: input (1), output (2), name (3), op_type (4), attribute (5)."""
    out = b"".join(_bytes(1, i) for i in inputs) + b"".join(_bytes(2, o) for o in outputs)
    out += _bytes(3, f"{op}_{outputs[0]}") + _bytes(4, op)
    for name, value in attrs.items():
        if isinstance(value, int):
            attr = _bytes(1, name) + _int(3, value) + _int(20, _ATTR_INT)
        else:
            attr = _bytes(1, name) + b"".join(_int(8, v) for v in value) + _int(20, _ATTR_INTS)
        out += _bytes(5, attr)
    return out


def model(
    nodes: Sequence[bytes],
    inputs: Sequence[bytes],
    outputs: Sequence[bytes],
    initializers: Sequence[bytes] = (),
) -> bytes:
    """ModelProto: ir_version (1), producer_name (2), graph (7), opset_import (8)."""
    graph = b"".join(_bytes(1, n) for n in nodes) + _bytes(2, "test")
    graph += b"".join(_bytes(5, t) for t in initializers)
    graph += b"".join(_bytes(11, i) for i in inputs) + b"".join(_bytes(12, o) for o in outputs)
    opset = _bytes(1, "") + _int(2, _OPSET)
    return _int(1, _IR_VERSION) + _bytes(2, "avapp-tests") + _bytes(7, graph) + _bytes(8, opset)


def _image_mean(input_hw: tuple[int, int], dims: int) -> tuple[list[bytes], list[bytes], str]:
    """Nodes giving each image's mean as a (B, 1, ..., 1) tensor of rank ``dims``."""
    shape = np.array([-1] + [1] * (dims - 1), dtype=np.int64)
    nodes = [
        node("ReduceMean", ["images"], ["mean4"], axes=[1, 2, 3], keepdims=1),
        node("Reshape", ["mean4", "mean_shape"], ["mean"]),
    ]
    return nodes, [tensor("mean_shape", shape)], "mean"


def constant_boxes_model(
    layout: str, rows: npt.ArrayLike, *, input_hw: tuple[int, int] = (64, 96), shift_px: float = 0.0
) -> bytes:
    """A model whose output is ``rows`` in ``layout`` ("yolov5", "yolov8", "nms"), per image."""
    h, w = input_hw
    base = np.asarray(rows, dtype=np.float32)
    if layout == "yolov8":
        base = base.T.copy()  # (4 + C, N)
        shift = np.zeros((base.shape[0], 1), dtype=np.float32)
        shift[0, 0] = shift_px
    else:
        shift = np.zeros((1, base.shape[1]), dtype=np.float32)
        shift[0, 0] = shift_px
    mean_nodes, inits, mean = _image_mean(input_hw, 3)
    nodes = [*mean_nodes, node("Mul", [mean, "shift"], ["shifted"]), node("Add", ["shifted", "base"], ["output0"])]
    inits += [tensor("shift", shift[None]), tensor("base", base[None])]
    out_dims: list[int | str] = ["batch", *base.shape]
    return model(
        nodes,
        [value_info("images", FLOAT, ["batch", 3, h, w])],
        [value_info("output0", FLOAT, out_dims)],
        inits,
    )


def flat_nms_model(rows: npt.ArrayLike, *, input_hw: tuple[int, int] = (64, 96)) -> bytes:
    """YOLOv7 ``--end2end`` style: one output (K, 7) of batch x1 y1 x2 y2 class score."""
    h, w = input_hw
    base = np.asarray(rows, dtype=np.float32)
    nodes = [
        node("ReduceMean", ["images"], ["mean"], axes=[0, 1, 2, 3], keepdims=0),
        node("Mul", ["mean", "zero"], ["nothing"]),
        node("Add", ["nothing", "base"], ["output"]),
    ]
    inits = [tensor("zero", np.zeros((), dtype=np.float32)), tensor("base", base)]
    return model(
        nodes, [value_info("images", FLOAT, ["batch", 3, h, w])], [value_info("output", FLOAT, ["k", 7])], inits
    )


def efficient_nms_model(
    boxes: npt.ArrayLike,
    scores: npt.ArrayLike,
    classes: npt.ArrayLike,
    count: int,
    *,
    input_hw: tuple[int, int] = (64, 96),
) -> bytes:
    """TensorRT EfficientNMS style outputs: num_dets (B, 1), det_boxes (B, K, 4), det_scores, det_classes (B, K)."""
    h, w = input_hw
    b = np.asarray(boxes, dtype=np.float32)
    s = np.asarray(scores, dtype=np.float32)
    c = np.asarray(classes, dtype=np.float32)
    k = len(s)
    nodes = [
        node("ReduceMean", ["images"], ["mean4"], axes=[1, 2, 3], keepdims=1),
        node("Mul", ["mean4", "zero"], ["z4"]),
        node("Reshape", ["z4", "shape3"], ["z3"]),
        node("Reshape", ["z4", "shape2"], ["z2"]),
        node("Add", ["z3", "boxes"], ["det_boxes"]),
        node("Add", ["z2", "scores"], ["det_scores"]),
        node("Add", ["z2", "classes"], ["classes_f"]),
        node("Cast", ["classes_f"], ["det_classes"], to=INT32),
        node("Add", ["z2", "count"], ["count_f"]),
        node("Cast", ["count_f"], ["num_dets"], to=INT32),
    ]
    inits = [
        tensor("zero", np.zeros((), dtype=np.float32)),
        tensor("shape3", np.array([-1, 1, 1], dtype=np.int64)),
        tensor("shape2", np.array([-1, 1], dtype=np.int64)),
        tensor("boxes", b[None]),
        tensor("scores", s[None]),
        tensor("classes", c[None]),
        tensor("count", np.array([[float(count)]], dtype=np.float32)),
    ]
    return model(
        nodes,
        [value_info("images", FLOAT, ["batch", 3, h, w])],
        [
            value_info("num_dets", INT32, ["batch", 1]),
            value_info("det_boxes", FLOAT, ["batch", k, 4]),
            value_info("det_scores", FLOAT, ["batch", k]),
            value_info("det_classes", INT32, ["batch", k]),
        ],
        inits,
    )


def wrong_rank_model() -> bytes:
    """A valid model whose input is rank 3 (not an image batch)."""
    nodes = [node("Relu", ["images"], ["output0"])]
    return model(nodes, [value_info("images", FLOAT, [1, 3, 64])], [value_info("output0", FLOAT, [1, 3, 64])])
