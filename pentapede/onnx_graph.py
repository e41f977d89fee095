"""ONNX graphs written op by op with ``onnx.helper``: the builder and the layers that the
student's export (``student/export.py``) and the teacher's (``teacher/export.py``) share, and
an onnxruntime session for their parity checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

OPSET = 17


class Graph:
    """Accumulates nodes and initialisers with unique names."""

    def __init__(self):
        self.nodes: list = []
        self.inits: list = []
        self._count = 0

    def name(self, hint: str) -> str:
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, hint: str, value: np.ndarray) -> str:
        name = self.name(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op_type: str, inputs: list[str], hint: str | None = None, out=None, **attrs):
        out = out or self.name(hint or op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def model(self, name: str, inputs: list, outputs: list, producer: str) -> onnx.ModelProto:
        """The checked model of the nodes so far."""
        graph = helper.make_graph(self.nodes, name, inputs, outputs, self.inits)
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name=producer
        )
        model.ir_version = min(model.ir_version, 9)  # readable by onnxruntime >= 1.16
        onnx.checker.check_model(model, full_check=True)
        return model


def activation(g: Graph, x: str, kind: str) -> str:
    """flax's elu, relu, tanh or swish of ``x``."""
    if kind == "elu":
        return g.op("Elu", [x], alpha=1.0)
    if kind == "relu":
        return g.op("Relu", [x])
    if kind == "tanh":
        return g.op("Tanh", [x])
    if kind == "swish":
        return g.op("Mul", [x, g.op("Sigmoid", [x])])
    raise ValueError(f"export: unsupported activation {kind!r}")


def dense(g: Graph, x: str, layer: dict, hint: str, out: str | None = None) -> str:
    """A flax Dense layer ({"kernel" [in, out], "bias"}) of a [N, in] input."""
    w = g.const(f"{hint}_kernel", np.asarray(layer["kernel"], np.float32))
    b = g.const(f"{hint}_bias", np.asarray(layer["bias"], np.float32))
    return g.op("Gemm", [x, w, b], hint=hint, out=out)


def make_session(path_or_model, threads: int = 1):
    """An onnxruntime CPU session with ``threads`` intra-op threads and one inter-op thread."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    src = path_or_model
    if isinstance(src, onnx.ModelProto):
        src = src.SerializeToString()
    elif isinstance(src, Path):
        src = str(src)
    return ort.InferenceSession(src, sess_options=opts, providers=["CPUExecutionProvider"])
