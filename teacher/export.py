"""A teacher's deterministic policy as ONNX, written op by op (``pentapede.onnx_graph``).

An ROA teacher (teacher/roa.py) is exported with its adapted latent, what a robot can run:
inputs ``state`` [N, S] (the observation the actor reads beside the latent, teacher-roa's
obs["privileged_without_linvel"]) and ``proprio_history`` [N, H * P] (obs["proprio_history"], newest
first); phi estimates z_hat from the history and the policy acts on [state, z_hat]; the
extrinsics are not an input. A plain teacher takes ``obs`` [N, n] (obs[train.obs_key]).
Output ``action`` [N, A]: the policy mean clipped to [-1, 1], zero on inactive joints, as
``acting.deterministic_action``. The running observation normaliser is Sub / Div / Clip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from onnx import TensorProto, helper

from pentapede.onnx_graph import Graph, activation, dense, make_session

__all__ = ["build_model", "export_onnx", "input_names", "parity", "random_inputs"]


def input_names(policy) -> dict[str, int]:
    """The model's inputs and their widths: the observation keys they take."""
    if not policy.config.roa.enabled:
        return {policy.obs_key: int(policy.meta["obs_size"])}
    state_key = policy.obs_key.split("+")[0]
    s, _, h = policy.meta["obs_parts"]
    return {state_key: int(s), "proprio_history": int(h)}


def _normalise(g: Graph, x: str, policy, part: slice, hint: str) -> str:
    cfg = policy.config.ppo
    if not cfg.normalize_obs:
        return x
    stats = policy.obs_stats
    mean = np.asarray(stats.mean, np.float32)[part]
    std = np.sqrt(np.asarray(stats.var, np.float32)[part] + 1e-8)
    x = g.op("Sub", [x, g.const(f"{hint}_mean", mean)])
    x = g.op("Div", [x, g.const(f"{hint}_std", std)])
    clip = np.float32(cfg.obs_clip)
    return g.op(
        "Clip", [x, g.const("clip_lo", np.array(-clip)), g.const("clip_hi", np.array(clip))]
    )


def _mlp(g: Graph, x: str, layers: dict, kind: str, hint: str) -> str:
    """flax's teacher MLP ({"Dense_0", ...}: activations between, the last linear)."""
    names = sorted(layers, key=lambda k: int(k.split("_")[-1]))
    for i, name in enumerate(names):
        x = dense(g, x, layers[name], f"{hint}_{i}")
        if i < len(names) - 1:
            x = activation(g, x, kind)
    return x


def _adaptation(g: Graph, history: str, p: dict, steps: int, kind: str) -> str:
    """phi (roa.AdaptationModule) of a normalised [N, steps * P] history -> [N, Z]."""
    x = g.op("Reshape", [history, g.const("history_shape", np.array([0, steps, -1], np.int64))])
    embed = p["embed"]
    x = g.op("MatMul", [x, g.const("embed_kernel", np.asarray(embed["kernel"], np.float32))])
    x = activation(g, g.op("Add", [x, g.const("embed_bias", np.asarray(embed["bias"]))]), kind)
    x = g.op("Transpose", [x], perm=[0, 2, 1])  # [N, C, T] for the convolutions
    convs = sorted((k for k in p if k.startswith("conv_")), key=lambda k: int(k[5:]))
    for name in convs:
        kernel = np.asarray(p[name]["kernel"], np.float32)  # flax [K, in, out] -> ONNX [out, in, K]
        w = g.const(f"{name}_kernel", np.transpose(kernel, (2, 1, 0)))
        b = g.const(f"{name}_bias", np.asarray(p[name]["bias"], np.float32))
        x = g.op("Conv", [x, w, b], hint=name, kernel_shape=[kernel.shape[0]], strides=[2])
        x = activation(g, x, kind)
    x = g.op("Transpose", [x], perm=[0, 2, 1])  # back to [N, T', C]: flatten as flax does
    x = g.op("Flatten", [x], axis=1)
    return dense(g, x, p["head"], "head")


def build_model(policy):
    """The ONNX model of a ``TeacherPolicy`` (an ROA teacher loaded with latent="adapted")."""
    cfg = policy.config
    if cfg.roa.enabled and policy.latent != "adapted":
        raise ValueError("export: load an ROA teacher with latent='adapted' (what a robot runs)")
    p = policy.params["params"]
    kind = cfg.network.activation
    g = Graph()
    names = input_names(policy)
    inputs = [
        helper.make_tensor_value_info(k, TensorProto.FLOAT, ["N", w]) for k, w in names.items()
    ]
    action_size = int(policy.meta["action_size"])
    outputs = [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", action_size])]
    if cfg.roa.enabled:
        state_key, (s, e, h) = next(iter(names)), policy.meta["obs_parts"]
        state = _normalise(g, state_key, policy, slice(0, s), "state")
        history = _normalise(g, "proprio_history", policy, slice(s + e, s + e + h), "history")
        steps = int(cfg.env["proprio_history_length"])
        z_hat = _adaptation(g, history, p["adaptation"], steps, kind)
        mean = _mlp(g, g.op("Concat", [state, z_hat], axis=1), p["policy"], kind, "policy")
    else:
        obs = _normalise(g, next(iter(names)), policy, slice(None), "obs")
        mean = _mlp(g, obs, p["MLP_0"], kind, "policy")
    one = np.float32(1.0)
    mean = g.op("Clip", [mean, g.const("lo", np.array(-one)), g.const("hi", np.array(one))])
    mask = np.asarray(policy.meta["action_mask"], np.float32)
    g.op("Mul", [mean, g.const("action_mask", mask)], out="action")
    return g.model("pentapede_teacher", inputs, outputs, "pentapede.teacher.export")


def export_onnx(policy, path: str | Path) -> Path:
    """Write ``policy`` (see ``build_model``) to ``path`` as ONNX; return the path."""
    from pentapede.atomic_files import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, build_model(policy).SerializeToString())
    return path


def random_inputs(policy, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random observations of the policy's inputs (N(0, 3^2)), plus random extrinsics for an
    ROA teacher (which the adapted policy must ignore)."""
    rng = np.random.default_rng(seed)
    names = dict(input_names(policy))
    if policy.config.roa.enabled:
        names["extrinsics"] = int(policy.meta["obs_parts"][1])
    return {k: (3.0 * rng.standard_normal((batch, w))).astype(np.float32) for k, w in names.items()}


def parity(policy, path_or_model, batch: int = 8) -> float:
    """Max abs difference of onnxruntime's action and the JAX policy's on random inputs."""
    obs = random_inputs(policy, batch)
    want = np.asarray(policy(obs))
    feed = {k: obs[k] for k in input_names(policy)}
    (got,) = make_session(path_or_model).run(["action"], feed)
    return float(np.max(np.abs(got - want)))
