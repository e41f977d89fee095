"""The student's inference function as an ONNX graph, written op by op with ``onnx.helper``.

The graph is ``networks.make_apply_fn`` in ONNX: inputs ``image`` [N, H, W, 3k]
(uint8, or float32 holding the same 0..255 values) and ``state`` [N, 93] float32;
outputs ``action`` [N, 18], ``ball`` [N, 7] (alpha probability, ball - camera,
ball - base; base frame, m) and ``alpha_logit`` [N, 1]. The image is transposed to
NCHW once for the convs (flax kernels HWIO -> ONNX OIHW) and back to NHWC before the
flatten, so the dense layer sees flax's (h, w, c) order. The state normaliser is
Sub / Div / Clip with the checkpoint's statistics as initialisers; a ``measured`` student
multiplies the columns it does not read (the trees, the base's linear velocity) by 0, so a
robot passes any finite value there (0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

from pentapede.onnx_graph import Graph, activation, dense, make_session
from student.networks import NetworkConfig

INPUTS = ("image", "state")
OUTPUTS = ("action", "ball", "alpha_logit")
__all__ = ["build_model", "export_onnx", "make_session", "parity", "random_inputs"]


def build_model(
    config: NetworkConfig, params, normalizer: dict, image_dtype: str = "uint8"
) -> onnx.ModelProto:
    """The ONNX model of the student with ``params`` (flax variables) and ``normalizer``."""
    if image_dtype not in ("uint8", "float32"):
        raise ValueError(f"export: image_dtype must be uint8 or float32, got {image_dtype!r}")
    p = params["params"] if "params" in params else params
    g = Graph()
    h, w, c = config.image_shape
    elem = TensorProto.UINT8 if image_dtype == "uint8" else TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("image", elem, ["N", h, w, c]),
        helper.make_tensor_value_info("state", TensorProto.FLOAT, ["N", config.state_size]),
    ]
    outputs = [
        helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", config.action_size]),
        helper.make_tensor_value_info("ball", TensorProto.FLOAT, ["N", 7]),
        helper.make_tensor_value_info("alpha_logit", TensorProto.FLOAT, ["N", 1]),
    ]

    # Image: uint8 -> float / 255 - 0.5, NHWC -> NCHW.
    x = g.op("Cast", ["image"], to=TensorProto.FLOAT) if image_dtype == "uint8" else "image"
    x = g.op("Div", [x, g.const("c255", np.array(255.0, np.float32))])
    x = g.op("Sub", [x, g.const("half", np.array(0.5, np.float32))])
    x = g.op("Transpose", [x], perm=[0, 3, 1, 2])
    pad = config.conv_kernel // 2
    enc = p["encoder"]
    for i in range(len(config.conv_channels)):
        layer = enc[f"conv_{i}"]
        kernel = np.transpose(np.asarray(layer["kernel"], np.float32), (3, 2, 0, 1))  # OIHW
        wk = g.const(f"conv_{i}_kernel", kernel)
        bk = g.const(f"conv_{i}_bias", np.asarray(layer["bias"], np.float32))
        x = g.op(
            "Conv",
            [x, wk, bk],
            hint=f"conv_{i}",
            kernel_shape=[config.conv_kernel, config.conv_kernel],
            strides=[2, 2],
            pads=[pad, pad, pad, pad],
        )
        x = activation(g, x, config.activation)
    x = g.op("Transpose", [x], perm=[0, 2, 3, 1])  # back to NHWC: flatten as flax does
    x = g.op("Flatten", [x], axis=1)
    latent = activation(g, dense(g, x, enc["latent"], "latent"), config.activation)

    # State: (s - mean) / std, clipped.
    s = g.op("Sub", ["state", g.const("state_mean", np.asarray(normalizer["mean"], np.float32))])
    s = g.op("Div", [s, g.const("state_std", np.asarray(normalizer["std"], np.float32))])
    clip = np.float32(config.state_clip)
    s = g.op("Clip", [s, g.const("clip_lo", np.array(-clip)), g.const("clip_hi", np.array(clip))])
    if config.state_input != "privileged":  # the columns it does not read: 0
        s = g.op("Mul", [s, g.const("state_mask", config.state_mask)])

    joint = g.op("Concat", [latent, s], axis=1)
    y = joint
    for i in range(len(config.policy_hidden)):
        y = activation(g, dense(g, y, p[f"policy_{i}"], f"policy_{i}"), config.activation)
    g.nodes.append(
        helper.make_node(
            "Gemm",
            [
                y,
                g.const("policy_out_kernel", np.asarray(p["policy_out"]["kernel"], np.float32)),
                g.const("policy_out_bias", np.asarray(p["policy_out"]["bias"], np.float32)),
            ],
            ["action"],
        )
    )

    a = joint  # the aux head reads [latent, normalised state] too
    if config.aux_hidden > 0:
        a = activation(g, dense(g, a, p["aux_0"], "aux_0"), config.activation)
    aux = dense(g, a, p["aux_out"], "aux_out")
    starts, ends, axes = (
        g.const("s0", np.array([0], np.int64)),
        g.const("s1", np.array([1], np.int64)),
        g.const("ax1", np.array([1], np.int64)),
    )
    g.op("Slice", [aux, starts, ends, axes], out="alpha_logit")
    big = g.const("s_end", np.array([np.iinfo(np.int64).max], np.int64))
    disp = g.op("Slice", [aux, ends, big, axes], hint="displacements")
    prob = g.op("Sigmoid", ["alpha_logit"])
    g.op("Concat", [prob, disp], out="ball", axis=1)

    return g.model("pentapede_student", inputs, outputs, "pentapede.student.export")


def export_onnx(student, path: str | Path, image_dtype: str = "uint8") -> Path:
    """Write ``student`` (a ``policy.StudentPolicy``) to ``path`` as ONNX; return the path."""
    from pentapede.atomic_files import atomic_write

    model = build_model(student.network, student.params, student.normalizer, image_dtype)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, model.SerializeToString())
    return path


def random_inputs(config: NetworkConfig, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random uint8 images and state obs of the student's sizes (state ~ N(0, 3^2))."""
    rng = np.random.default_rng(seed)
    return {
        "image": rng.integers(0, 256, (batch, *config.image_shape), dtype=np.uint8),
        "state": (3.0 * rng.standard_normal((batch, config.state_size))).astype(np.float32),
    }


def parity(student, path_or_model, batch: int = 8, image_dtype: str = "uint8") -> dict:
    """Max abs difference of onnxruntime's outputs and the JAX student's on random inputs."""
    inputs = random_inputs(student.network, batch)
    action, ball = student.infer(inputs["image"], inputs["state"])
    feed = {"image": inputs["image"].astype(image_dtype), "state": inputs["state"]}
    got_action, got_ball, _ = make_session(path_or_model).run(list(OUTPUTS), feed)
    return {
        "action": float(np.max(np.abs(got_action - np.asarray(action)))),
        "ball": float(np.max(np.abs(got_ball - np.asarray(ball)))),
    }
