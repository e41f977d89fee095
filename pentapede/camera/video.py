"""Videos of one env: the third-person ``track`` view with the hand camera (or a student's
view) as the picture-in-picture and the step's numbers written on it, as mp4 (OpenCV).
"""

from __future__ import annotations

import numpy as np

from pentapede.camera.gl_renderer import HandCameraRenderer, TrackingRenderer


def compose_frame(main: np.ndarray, inset: np.ndarray, lines: list[str]) -> np.ndarray:
    """A BGR video frame: ``main`` [H, W, 3] RGB, ``inset`` RGB in its top-right corner, text lines.

    The text goes top-left in white on a dark outline, so it reads on sky and floor.
    """
    import cv2

    frame = np.ascontiguousarray(main[..., ::-1])
    h, w = inset.shape[:2]
    margin = 8
    x0 = frame.shape[1] - w - margin
    frame[margin : margin + h, x0 : x0 + w] = inset[..., ::-1]
    cv2.rectangle(frame, (x0 - 1, margin - 1), (x0 + w, margin + h), (255, 255, 255), 1)
    scale = max(0.4, frame.shape[0] / 900)
    for i, text in enumerate(lines):
        org = (margin, margin + int((i + 1) * (30 * scale + 4)))
        cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA
        )
    return frame


def write_video(
    env,
    policy_fn,
    path: str,
    seconds: float = 10.0,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    inset: int | None = None,
) -> int:
    """Roll ``policy_fn`` (obs dict -> action [1, 18]) in one env and write an mp4; return frames.

    ``record_video`` with the hand camera as the picture-in-picture (``inset`` px square,
    a third of the height by default).
    """
    import jax

    inset = inset or max(32, height // 3)
    act = jax.jit(policy_fn)
    with HandCameraRenderer(env, inset, inset, tiles=1) as hand:  # one frame per call

        def view(state):
            return act(state.obs), hand.render(state)[0], []

        return record_video(env, view, path, seconds, seed, width, height)


def record_video(
    env, view, path: str, seconds: float = 10.0, seed: int = 0, width: int = 640, height: int = 480
) -> int:
    """Roll one env driven by ``view`` and write an mp4 of it; return the frames written.

    ``view(state) -> (action [1, 18], inset RGB [h, w, 3], lines)`` acts on the batched
    ``State`` of one env and gives the picture-in-picture and text lines of its frame.
    Each frame is the third-person ``track`` view with the inset and the step's alpha,
    distance to the ball and reward written on it (then ``lines``). One frame per control
    step, so the video plays in real time at ``1 / ctrl_dt`` frames/s.
    """
    import cv2
    import jax

    from pentapede.vec_env import VecEnv

    vec = VecEnv(env, 1)
    step_fn = jax.jit(vec.step)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(seed))
    fps = 1.0 / env.config.ctrl_dt
    steps = max(1, int(round(seconds * fps)))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"write_video: OpenCV cannot open {path} for writing (mp4v)")
    total = 0.0
    with TrackingRenderer(env, width, height, tiles=1) as track:  # one frame per call
        try:
            for t in range(steps):
                alpha = float(state.obs["privileged"][0, 0])
                dist = float(state.metrics["xy_distance"][0])
                lines = [
                    f"t {t * env.config.ctrl_dt:5.2f} s",
                    f"alpha {alpha:.0f}",
                    f"ball xy {dist:.2f} m",
                    f"reward {float(state.reward[0]):.3f} (sum {total:.2f})",
                ]
                action, inset, more = view(state)
                writer.write(compose_frame(track.render(state)[0], inset, lines + list(more)))
                state = step_fn(state, action)
                total += float(state.reward[0])
        finally:
            writer.release()
    return steps
