"""Behaviour cloning of the student: the loss, the jitted training step, validation.

MSE to the teacher's actions plus the auxiliary ball loss (BCE on in_picture,
in_picture-weighted MSE on the six displacements), Adam on minibatches, optional image
augmentation (brightness and colour jitter, random shifts; pure ``jnp`` in the
jitted step). The ball targets are the picture's (``ball_labels.picture_labels``): of
a shifted frame, from its shifted ball mask, the displacements re-aimed
(``ball_labels.ShiftedLabels``). ``Trainer`` holds the params and optimiser state and
fits them to ``samples.Samples`` (also inside DAgger rounds).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pentapede.observations import state_slices
from student import networks
from student.ball_labels import ShiftedLabels, mask_pixels, picture_labels, unpack_mask
from student.configs import TrainConfig
from student.samples import Samples
from teacher.checkpoint import restore_into

PROBE_ROWS = 1024  # training rows scored at every log (train/ metrics)
# prev_action's columns in the student's state (obs["state"]: the privileged obs after the ball)
PREV_ACTION = state_slices()["prev_action"]


def augment_images(key: jax.Array, x: jax.Array, cfg: TrainConfig) -> tuple[jax.Array, jax.Array]:
    """Jitter float images in [-0.5, 0.5] [B, H, W, 3k]: brightness, colour gains, shift.

    One draw per sample, shared by its stacked frames. Returns the images and each one's
    shift [B, 2] (rows, columns; int): a feature at pixel (r, c) is at (r - shift[0],
    c - shift[1]) after it.
    """
    b, h, w, c = x.shape
    key_bright, key_color, key_shift = jax.random.split(key, 3)
    x = x + 0.5
    gain = 1.0 + jax.random.uniform(key_bright, (b, 1, 1, 1), minval=-1, maxval=1) * cfg.brightness
    rgb = 1.0 + jax.random.uniform(key_color, (b, 1, 1, 3), minval=-1, maxval=1) * cfg.color
    x = jnp.clip(x * gain * jnp.tile(rgb, (1, 1, 1, c // 3)), 0.0, 1.0)
    s = cfg.max_shift
    shift = jnp.zeros((b, 2), jnp.int32)
    if s > 0:
        shift = jax.random.randint(key_shift, (b, 2), -s, s + 1)
        x = translate(x, shift, s)
    return x - 0.5, shift


def translate(x: jax.Array, shift: jax.Array, max_shift: int) -> jax.Array:
    """Images [B, H, W, C] whose content moved by ``shift`` [B, 2] (rows, columns, each in
    [-max_shift, max_shift]): the edge-padded crop, so pixel (r, c) of the result is pixel
    (r + shift[0], c + shift[1]) of ``x``, clamped to its edges."""
    b, h, w, c = x.shape
    s = max_shift
    padded = jnp.pad(x, ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, c))

    return jax.vmap(crop)(padded, shift + s)


def ball_targets(batch: dict, width: int, shift=None, max_shift: int = 0, labels=None):
    """The aux head's targets [B, 7] of a batch (``ball``: the truth, ``ball_mask``: the
    ball's packed pixels): ``picture_labels`` of its frames, or of its frames translated by
    ``shift`` (the mask moved as the images were; ``labels``, a ``ShiftedLabels``, re-aims
    the displacements)."""
    mask = unpack_mask(batch["ball_mask"], width)
    ball = batch["ball"]
    if shift is not None and max_shift > 0:
        mask = translate(mask[..., None], shift, max_shift)[..., 0]
        if labels is not None:
            ball = labels(ball, batch["state"], shift)
    return picture_labels(ball, mask_pixels(mask))


def drop_prev_action(key: jax.Array, s: jax.Array, rate: float) -> jax.Array:
    """Normalised student states [B, state_size] with ``prev_action`` set to 0 (its mean)
    in a ``rate`` share of the rows, drawn per row."""
    block = PREV_ACTION
    drop = jax.random.bernoulli(key, rate, (s.shape[0], 1))
    return s.at[:, block].set(jnp.where(drop, 0.0, s[:, block]))


def losses(action, aux, batch) -> dict[str, jax.Array]:
    """Loss terms of one batch: action MSE, alpha BCE, alpha-weighted displacement MSE.

    ``aux`` [B, 7] raw (alpha logit first); ``batch["ball"]`` the targets (``ball_targets``:
    alpha is in_picture). The displacements are 0 in the targets when the ball is not in
    the picture, so only those samples count for them:
    ball_mse = sum(alpha * |d_pred - d|^2) / (6 * max(sum(alpha), 1)).
    """
    alpha = batch["ball"][:, 0]
    action_mse = jnp.mean(jnp.square(action - batch["action"]))
    bce = jnp.mean(optax.sigmoid_binary_cross_entropy(aux[:, 0], alpha))
    sq = jnp.sum(jnp.square(aux[:, 1:] - batch["ball"][:, 1:]), axis=-1)
    ball_mse = jnp.sum(alpha * sq) / (6.0 * jnp.maximum(jnp.sum(alpha), 1.0))
    base_sq = jnp.sum(jnp.square(aux[:, 4:7] - batch["ball"][:, 4:7]), axis=-1)
    return {
        "action_mse": action_mse,
        "alpha_bce": bce,
        "ball_mse": ball_mse,
        "alpha_accuracy": jnp.mean((aux[:, 0] > 0) == (alpha > 0.5)),
        "ball_base_sq_sum": jnp.sum(alpha * base_sq),
        "visible": jnp.sum(alpha),
    }


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))


def make_train_step(net_cfg: networks.NetworkConfig, cfg: TrainConfig):
    """Jitted ``step(params, opt_state, normalizer, batch, key)``: (params, opt_state, metrics)."""
    net = networks.StudentNetwork(net_cfg)
    optimizer = make_optimizer(cfg)
    labels = None
    if cfg.augment and cfg.max_shift > 0 and cfg.shift_labels:
        labels = ShiftedLabels(net_cfg.image_height)

    def loss_fn(params, normalizer, batch, key):
        x = networks.image_to_float(batch["images"])
        shift = None
        if cfg.augment:
            x, shift = augment_images(key, x, cfg)
        targets = ball_targets(batch, net_cfg.image_width, shift, cfg.max_shift, labels)
        batch = {**batch, "ball": targets}
        s = networks.normalize_state(normalizer, batch["state"], net_cfg.state_clip)
        if cfg.prev_action_dropout > 0:
            s = drop_prev_action(jax.random.fold_in(key, 1), s, cfg.prev_action_dropout)
        action, aux = net.apply(params, x, s)
        terms = losses(action, aux, batch)
        total = terms["action_mse"] + cfg.aux_weight * (terms["alpha_bce"] + terms["ball_mse"])
        return total, terms

    def step(params, opt_state, normalizer, batch, key):
        (total, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, normalizer, batch, key
        )
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics = {
            "loss/total": total,
            "loss/action_mse": terms["action_mse"],
            "loss/alpha_bce": terms["alpha_bce"],
            "loss/ball_mse": terms["ball_mse"],
            "grad_norm": jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree.leaves(grads))),
        }
        return params, opt_state, metrics

    return jax.jit(step, donate_argnums=(0, 1))


def make_eval_fn(net_cfg: networks.NetworkConfig):
    """Jitted ``eval(params, normalizer, batch) -> loss terms`` (no augmentation)."""
    net = networks.StudentNetwork(net_cfg)

    def evaluate(params, normalizer, batch):
        x = networks.image_to_float(batch["images"])
        s = networks.normalize_state(normalizer, batch["state"], net_cfg.state_clip)
        action, aux = net.apply(params, x, s)
        return losses(action, aux, {**batch, "ball": ball_targets(batch, net_cfg.image_width)})

    return jax.jit(evaluate)


def validate(
    eval_fn,
    params,
    normalizer,
    samples: Samples,
    rows: np.ndarray,
    batch_size: int,
    prefix: str = "val",
) -> dict:
    """``{prefix}/`` metrics over ``rows``, without augmentation: action_mse, alpha_bce,
    alpha_accuracy and ball_position_rmse (m, ball - base, rows with the ball in the
    picture only)."""
    if len(rows) == 0:
        return {}
    sums = {"action_se": 0.0, "bce": 0.0, "correct": 0.0, "base_sq": 0.0, "visible": 0.0}
    for start in range(0, len(rows), batch_size):
        chunk = rows[start : start + batch_size]
        n = len(chunk)
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], batch_size - n)])
        batch = samples.batch(padded)
        if n < batch_size:  # pad rows count once, and they are the last row repeated
            batch = {k: v[:n] for k, v in batch.items()}
        t = jax.device_get(eval_fn(params, normalizer, batch))
        sums["action_se"] += float(t["action_mse"]) * n
        sums["bce"] += float(t["alpha_bce"]) * n
        sums["correct"] += float(t["alpha_accuracy"]) * n
        sums["base_sq"] += float(t["ball_base_sq_sum"])
        sums["visible"] += float(t["visible"])
    n = len(rows)
    out = {
        f"{prefix}/action_mse": sums["action_se"] / n,
        f"{prefix}/alpha_bce": sums["bce"] / n,
        f"{prefix}/alpha_accuracy": sums["correct"] / n,
    }
    if sums["visible"] > 0:
        out[f"{prefix}/ball_position_rmse"] = math.sqrt(sums["base_sq"] / sums["visible"])
    return out


class Trainer:
    """Params, optimiser state and the compiled step; ``fit(samples, rows, steps)`` trains."""

    def __init__(
        self,
        net_cfg: networks.NetworkConfig,
        cfg: TrainConfig,
        normalizer: dict,
        log_fn: Callable[[str], None] | None = print,
        metrics_path: Path | None = None,
    ):
        self.net_cfg, self.cfg = net_cfg, cfg
        self.normalizer = {k: jnp.asarray(v) for k, v in normalizer.items()}
        key = jax.random.PRNGKey(cfg.seed)
        key_init, self.key = jax.random.split(key)
        self.params = networks.init_params(net_cfg, key_init)
        self.opt_state = make_optimizer(cfg).init(self.params)
        self._step = make_train_step(net_cfg, cfg)
        self.eval_fn = make_eval_fn(net_cfg)
        self._rng = np.random.default_rng(cfg.seed)
        self.steps_done = 0
        self.records = 0  # lines in metrics.jsonl
        self.log_fn = log_fn
        self.metrics_path = metrics_path

    def log(self, record: dict, line: str | None = None) -> None:
        if self.metrics_path is not None:
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps(record) + "\n")
            self.records += 1
        if self.log_fn is not None and line:
            self.log_fn(line)

    def training_state(self) -> dict:
        """What a resumed run needs besides the params: optimiser state, keys, counters."""
        return {
            "opt_state": self.opt_state,
            "key": self.key,
            "rng": np.frombuffer(json.dumps(self._rng.bit_generator.state).encode(), np.uint8),
            "steps_done": np.int64(self.steps_done),
            "records": np.int64(self.records),
        }

    def restore(self, params, saved: dict, where: str) -> None:
        """Continue from ``params`` and a saved `training_state` (raw, from student.msgpack)."""
        self.params = jax.tree.map(jnp.asarray, params)
        opt_state = restore_into(self.opt_state, saved["opt_state"], "optimiser state", where)
        self.opt_state = jax.tree.map(jnp.asarray, opt_state)
        self.key = jnp.asarray(saved["key"], jnp.uint32)
        self._rng.bit_generator.state = json.loads(np.asarray(saved["rng"]).tobytes())
        self.steps_done, self.records = int(saved["steps_done"]), int(saved["records"])

    def fit(
        self, samples: Samples, train_rows: np.ndarray, val_rows: np.ndarray, steps: int, phase: str
    ) -> dict:
        """Run ``steps`` gradient steps on ``train_rows``; log every ``log_every``; last metrics."""
        cfg = self.cfg
        if len(train_rows) == 0:
            raise ValueError("student training: no training samples")
        batch_size = cfg.batch_size
        # A fixed subset of the training rows, scored without augmentation at every log
        # (train/): the loss on the same frames before and after, unlike the minibatches'.
        probe = np.sort(np.random.default_rng(cfg.seed).permutation(train_rows)[:PROBE_ROWS])

        def scores():
            args = (self.eval_fn, self.params, self.normalizer, samples)
            return {
                **validate(*args, probe, batch_size, "train"),
                **validate(*args, val_rows, batch_size, "val"),
            }

        first = {"phase": phase, "step": self.steps_done, **scores()}
        self.log(first, f"{phase} step {0:>6d}/{steps} | " + score_line(first))
        history: dict[str, list] = {}
        last: dict = first
        start = time.perf_counter()
        for i in range(1, steps + 1):
            rows = train_rows[self._rng.integers(0, len(train_rows), batch_size)]
            self.key, key_step = jax.random.split(self.key)
            self.params, self.opt_state, metrics = self._step(
                self.params, self.opt_state, self.normalizer, samples.batch(rows), key_step
            )
            self.steps_done += 1
            for k, v in metrics.items():
                history.setdefault(k, []).append(v)
            if i % cfg.log_every == 0 or i == steps:
                means = {k: float(np.mean(jax.device_get(v))) for k, v in history.items()}
                history = {}
                rate = i / max(time.perf_counter() - start, 1e-9)
                last = {"phase": phase, "step": self.steps_done, **means, **scores()}
                line = (
                    f"{phase} step {i:>6d}/{steps} | {loss_text(means)} | {rate:.0f} steps/s | "
                    + score_line(last)
                )
                self.log(last, line)
        return last


def loss_text(means: dict) -> str:
    """A progress line's losses: ``means`` of the training step's ``loss/`` metrics."""
    return (
        f"loss {means['loss/total']:.4f} (action {means['loss/action_mse']:.4f}, "
        f"alpha {means['loss/alpha_bce']:.3f}, ball {means['loss/ball_mse']:.4f})"
    )


def score_line(record: dict) -> str:
    """A progress line's scores: the ``train/`` and ``val/`` metrics in ``record``."""
    parts = []
    for prefix in ("train", "val"):
        if f"{prefix}/action_mse" not in record:
            continue
        text = f"{prefix} action {record[f'{prefix}/action_mse']:.4f}"
        text += f" alpha acc {record[f'{prefix}/alpha_accuracy']:.3f}"
        if f"{prefix}/ball_position_rmse" in record:
            text += f" ball {record[f'{prefix}/ball_position_rmse']:.3f} m"
        parts.append(text)
    return " | ".join(parts)
