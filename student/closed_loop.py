"""The student as an ``evaluate`` policy: ``ClosedLoopStudent`` renders each step, acts and
scores its ball head against the labels of its own picture.

It drives ``pentapede.evaluation.evaluate`` (scripts/evaluate.py, scripts/robustness.py) and
the student's video (``student.video``); the loaded policy it runs is ``student.policy``'s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from student.ball_labels import BIN_NAMES, DISTANCE_BINS, LABELS, BallPictures, picture_labels
from student.policy import FrameStacker, StudentPolicy


class ClosedLoopStudent:
    """The student as an ``evaluate`` policy: renders each step, acts, scores its ball head.

    ``__call__(state) -> action [B, 18]`` renders the hand camera of a batched
    ``State`` (the student's renderer, ``StudentPolicy.make_renderer``; ``frames`` keeps
    them), stacks frames and runs the student, and labels the state from its picture
    (``ball_labels``: the ball's pixels in that frame, the ray camera's segmentation with
    the frame's looks; ``labels`` keeps them); ``observe(state, alive)`` (called by
    ``pentapede.evaluation.evaluate`` after each act) compares the ball prediction of
    that state with them; ``summary()`` gives ball_in_picture (share of alive steps with
    the ball in the picture), ball_position_rmse (m, |predicted - true ball - base| over
    the alive steps with the ball in the picture) and the same in camera-ball distance
    bins (``ball_position_rmse_bins``: rmse and steps of each), ball_camera_rmse,
    ball_alpha_accuracy (its alpha against in_picture), ball_visible_steps, and the
    ``renderer`` and ``labels`` an evaluation file names (``pentapede.provenance``).
    """

    def __init__(
        self,
        student: StudentPolicy,
        env,
        workers: int = 1,
        renderer=None,
        randomization: str = "none",
        seed: int = 0,
    ):
        from pentapede.camera import gl_backend
        from pentapede.camera.ray_renderer import RayRenderer

        self.student = student
        self._own = renderer is None
        self.renderer = renderer or student.make_renderer(
            env, workers, randomization=randomization, seed=seed
        )
        net = student.network
        self._ray = isinstance(self.renderer, RayRenderer)
        if self._ray:
            pictures = BallPictures(env, self.renderer.camera)
            self.renderer_name = f"raycam (image randomization: {randomization})"
        else:
            pictures = BallPictures.for_env(env, net.image_height, net.image_width)
            self.renderer_name = f"gl ({gl_backend.describe()}; {workers} render worker(s))"
        self._ball_geom = pictures.ball_geom
        self._truth = jax.jit(pictures.truth)
        self._pixels = jax.jit(
            lambda d: jnp.sum(pictures.camera.segment_batch(d) == pictures.ball_geom, axis=(1, 2))
        )
        self._stacker: FrameStacker | None = None
        self._ball: np.ndarray | None = None
        self.frames: np.ndarray | None = None  # the last frames drawn, [B, H, W, 3]
        self.labels: np.ndarray | None = None  # their picture labels [B, 7]
        self._distance: np.ndarray | None = None  # camera to ball, m [B]
        names = ("sq_base", "sq_camera", "visible", "correct", "steps")
        self._sums = {name: 0.0 for name in names}
        self._bins = {name: [0.0, 0.0] for name in BIN_NAMES}  # squared error sum, steps

    def __call__(self, state) -> jax.Array:
        if self._ray:
            frames, seg = self.renderer.render_segment(state)
            pixels = np.sum(seg == self._ball_geom, axis=(1, 2))
        else:
            frames = self.renderer.render(state)
            pixels = np.asarray(self._pixels(state.data))
        self.frames = frames
        truth = np.asarray(self._truth(state.data))
        self.labels = np.asarray(picture_labels(jnp.asarray(truth), jnp.asarray(pixels)))
        self._distance = np.linalg.norm(truth[:, 1:4], axis=-1)
        if self._stacker is None:
            self._stacker = self.student.make_stacker(frames.shape[0])
        new = np.asarray(state.info["step"]) == 0
        images = self._stacker.push(frames, new)
        action, ball = self.student.infer(images, state.obs["state"])
        self._ball = np.asarray(ball)
        return action

    @property
    def ball(self) -> np.ndarray | None:
        """The ball values [B, 7] its last call predicted (alpha, ball - camera, ball - base)."""
        return self._ball

    def observe(self, state, alive) -> None:
        truth = self.labels.astype(np.float64)
        alive = np.asarray(alive, np.float64)
        pred = self._ball
        visible = alive * (truth[:, 0] > 0.5)
        sq_base = np.sum((pred[:, 4:7] - truth[:, 4:7]) ** 2, -1)
        s = self._sums
        s["sq_camera"] += float((visible * np.sum((pred[:, 1:4] - truth[:, 1:4]) ** 2, -1)).sum())
        s["sq_base"] += float((visible * sq_base).sum())
        s["visible"] += float(visible.sum())
        s["correct"] += float((alive * ((pred[:, 0] > 0.5) == (truth[:, 0] > 0.5))).sum())
        s["steps"] += float(alive.sum())
        which = np.digitize(self._distance, DISTANCE_BINS)
        for i, name in enumerate(BIN_NAMES):
            here = visible * (which == i)
            self._bins[name][0] += float((here * sq_base).sum())
            self._bins[name][1] += float(here.sum())

    def summary(self) -> dict:
        s = self._sums
        n = s["visible"]
        bins = {
            name: {"rmse": float(np.sqrt(sq / steps)) if steps else None, "steps": int(steps)}
            for name, (sq, steps) in self._bins.items()
        }
        return {  # the RMSEs are None (JSON null) when the ball was never in the picture
            "ball_in_picture": float(n / max(s["steps"], 1.0)),
            "ball_position_rmse": float(np.sqrt(s["sq_base"] / n)) if n else None,
            "ball_position_rmse_bins": bins,
            "ball_camera_rmse": float(np.sqrt(s["sq_camera"] / n)) if n else None,
            "ball_alpha_accuracy": float(s["correct"] / max(s["steps"], 1.0)),
            "ball_visible_steps": int(n),
            "renderer": self.renderer_name,
            "labels": dict(LABELS),
        }

    def close(self) -> None:
        if self._own:
            self.renderer.close()
