"""Videos of the student in closed loop: the inset is the frame it sees, its ball marked on it.

``write_student_video`` drives one env with the student (``closed_loop.ClosedLoopStudent``:
its renderer, its image size, its frame stack) through ``pentapede.camera.video.record_video``.
The inset is the newest frame the student was given, upscaled without smoothing, with
the ball its aux head predicts (``ball_from_camera``, projected through the camera's
fovy) and the true ball's projection drawn on it in two colours, and a legend.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from pentapede import model as model_lib
from student import policy as policy_lib
from student.closed_loop import ClosedLoopStudent

TRUE_RGB = (0, 255, 0)  # the true ball: a green ring
PREDICTED_RGB = (255, 255, 0)  # the aux head's ball: a yellow cross


def project(point: np.ndarray, height: int, width: int, fovy_deg: float):
    """Image position (column, row; pixel centres at i + 0.5, row 0 at the top) of a point
    in a MuJoCo camera's frame (x right, y up, looking along -z), or None behind it.

    As ``pentapede.camera.ray_camera`` casts its rays: x / -z = tan(fovy / 2) * width / height at
    the right edge, y / -z = tan(fovy / 2) at the top.
    """
    x, y, z = (float(v) for v in point)
    if z >= -1e-6:
        return None
    tan_y = math.tan(math.radians(fovy_deg) / 2)
    tan_x = tan_y * width / height
    col = (x / -z / tan_x + 1) * width / 2
    row = (1 - y / -z / tan_y) * height / 2
    return col, row


class StudentView:
    """``record_video``'s view of a student: it renders, acts, and marks its frame.

    ``__call__(state) -> (action [1, 18], inset RGB [size, size, 3], lines)`` for the
    batched ``State`` of one env; ``renderer`` names what draws the student's frames
    (``policy.RENDERERS``; default: its config's). ``frame`` and ``ball`` keep the last
    frame the student saw ([H, W, 3]) and its ball values ([7]).
    """

    def __init__(self, student: policy_lib.StudentPolicy, env, size: int, renderer=None):
        self.renderer = student.make_renderer(env, 1, renderer)  # renderer: a RENDERERS name
        self.actor = ClosedLoopStudent(student, env, renderer=self.renderer)
        self.size = size
        m = env.mj_model
        self._cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, model_lib.CAMERA)
        self._base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
        ball = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ball")
        self._ball_mocap = int(m.body_mocapid[ball])
        self.fovy = float(m.cam_fovy[self._cam])
        self.frame: np.ndarray | None = None
        self.ball: np.ndarray | None = None

    def __call__(self, state):
        action = self.actor(state)
        self.frame, self.ball = np.asarray(self.actor.frames[0]), np.asarray(self.actor.ball[0])
        d = state.data
        cam_pos = np.asarray(d.cam_xpos[0, self._cam], np.float64)
        cam_mat = np.asarray(d.cam_xmat[0, self._cam], np.float64).reshape(3, 3)
        base_mat = np.asarray(d.xmat[0, self._base], np.float64).reshape(3, 3)
        # ball - camera: predicted in the base frame (as obs["privileged"][1:4]); true from
        # the ball's pose. Both into the camera frame.
        predicted = cam_mat.T @ (base_mat @ self.ball[1:4])
        truth = cam_mat.T @ (np.asarray(d.mocap_pos[0, self._ball_mocap], np.float64) - cam_pos)
        alpha = self.ball[0]
        inset = self.draw(self.frame, truth, predicted if alpha > 0.5 else None)
        labels = self.actor.labels[0]  # the frame's own: in_picture, ball - camera, ball - base
        lines = [f"student alpha {alpha:.2f} (in the picture: {labels[0]:.0f})"]
        if alpha > 0.5 and labels[0] > 0.5:
            error = np.linalg.norm(self.ball[1:4] - labels[1:4])
            lines.append(f"student ball error {error:.2f} m")
        return action, inset, lines

    def draw(self, frame: np.ndarray, truth, predicted=None) -> np.ndarray:
        """``frame`` [H, W, 3] upscaled to ``size`` (nearest: its pixels stay whole) with the
        camera-frame points ``truth`` and ``predicted`` (None: not drawn) marked, and a legend."""
        import cv2

        h, w = frame.shape[:2]
        inset = cv2.resize(frame, (self.size, self.size), interpolation=cv2.INTER_NEAREST)
        sx, sy = self.size / w, self.size / h
        marker = max(6, self.size // 12)

        def at(point):
            uv = project(point, h, w, self.fovy) if point is not None else None
            if uv is None or not (0 <= uv[0] <= w and 0 <= uv[1] <= h):
                return None
            return round(uv[0] * sx - 0.5), round(uv[1] * sy - 0.5)

        if (p := at(truth)) is not None:
            cv2.circle(inset, p, marker // 2, TRUE_RGB, 1, cv2.LINE_8)
        if (p := at(predicted)) is not None:
            cv2.drawMarker(inset, p, PREDICTED_RGB, cv2.MARKER_CROSS, marker, 1, cv2.LINE_8)
        scale = max(0.3, self.size / 400)
        for i, (text, colour) in enumerate((("o true", TRUE_RGB), ("+ student", PREDICTED_RGB))):
            org = (4, self.size - 6 - i * int(28 * scale + 4))
            cv2.putText(
                inset, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA
            )
            cv2.putText(inset, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
        return inset

    def close(self) -> None:
        self.renderer.close()


def write_student_video(
    student: policy_lib.StudentPolicy,
    env,
    path: str,
    inset: int | None = None,
    renderer: str | None = None,
    **video,
) -> int:
    """An mp4 of ``student`` driving one env; returns the frames written.

    ``video``: ``record_video``'s seconds, seed, width and height. ``inset``: px square, a
    third of the height by default. ``renderer`` (``policy.RENDERERS``): what draws the
    student's frames, by default the one in its config.
    """
    from pentapede.camera.video import record_video

    view = StudentView(student, env, inset or max(32, video.get("height", 480) // 3), renderer)
    try:
        return record_video(env, view, path, **video)
    finally:
        view.close()
