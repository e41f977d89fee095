"""The ray camera for the host: numpy frames of a batched ``State``, as the GL renderer gives them.

``RayRenderer`` jits a :class:`~pentapede.camera.ray_camera.RayCamera`'s batch methods
and, with an image randomizer, keeps each env's looks for its episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.camera.ray_camera import RayCamera
from pentapede.camera.ray_inputs import Looks
from pentapede.camera.settings import HAND_CAMERA, render_model


class RayRenderer:
    """The ray camera behind ``gl_renderer.CameraRenderer``'s interface.

    ``render(state)`` -> numpy uint8 [B, H, W, 3] for a batched ``State`` or ``mjx.Data``
    ([H, W, 3] for one env's), drawn on the device by a :class:`RayCamera` of the model as
    the GL renderer sets it up (``settings.render_model``: its clip planes); ``camera``
    is that RayCamera, for use inside jitted code. ``close`` has nothing to free.

    ``randomizer`` (a ``randomization.ImageRandomizer``, whose camera is then this one):
    each env's looks are drawn when its episode starts (a ``State`` whose ``info["step"]``
    is 0; a bare ``Data``: on the first call) from ``seed``, and kept for the episode; the
    sensor noise is new in every frame. ``render_segment(state)`` gives
    the frames and their geom ids [B, H, W] from one trace, with the same looks.
    """

    def __init__(
        self,
        env,
        width: int = 64,
        height: int = 64,
        camera: str = HAND_CAMERA,
        randomizer=None,
        seed: int = 0,
    ):
        model = getattr(env, "mj_model", env)
        self.width, self.height = width, height
        self.randomizer = randomizer
        if randomizer is None:
            self.camera = RayCamera(render_model(model, width, height), height, width, camera)
        else:
            self.camera = randomizer.camera
            if (self.camera.height, self.camera.width) != (height, width):
                raise ValueError(
                    f"RayRenderer: the randomizer's camera draws {self.camera.height}x"
                    f"{self.camera.width}, not {height}x{width}"
                )
        self._batch = jax.jit(self.camera.render_batch)
        self._single = jax.jit(self.camera.render)
        self._both = jax.jit(self.camera.render_segment_batch)
        if randomizer is not None:
            self._draw = jax.jit(randomizer.draw, static_argnums=1)
            self._redraw = jax.jit(randomizer.redraw)
        self._key = jax.random.PRNGKey(seed)
        self._calls = 0
        self._envs: int | None = None  # the batch the looks were drawn for
        self.looks: Looks | None = None  # the envs' looks of the last frame ([B] axes)

    def render(self, state) -> np.ndarray:
        data = getattr(state, "data", state)
        single = np.ndim(data.geom_xpos) == 2  # one env's [ngeom, 3]
        if self.randomizer is None:
            return np.asarray((self._single if single else self._batch)(data))
        return self.render_segment(state)[0]

    def render_segment(self, state) -> tuple[np.ndarray, np.ndarray]:
        """(frames uint8 [B, H, W, 3], geom ids int32 [B, H, W]; unbatched for one env's)."""
        data = getattr(state, "data", state)
        single = np.ndim(data.geom_xpos) == 2  # one env's [ngeom, 3]
        if single:
            data = jax.tree.map(lambda x: x[None], data)
            state = jax.tree.map(lambda x: x[None], state)
        looks, noise = self._next_looks(state, data.geom_xpos.shape[0])
        frames, seg = map(np.asarray, self._both(data, looks, noise))
        return (frames[0], seg[0]) if single else (frames, seg)

    def _next_looks(self, state, n: int):
        """The looks of this frame ([n] axes; redrawn for envs starting an episode) and its
        noise keys [n, 2] (None without a randomizer)."""
        if self.randomizer is None:
            return None, None
        key = jax.random.fold_in(self._key, self._calls)
        self._calls += 1
        info = getattr(state, "info", None)
        if self._envs != n:
            self.looks, self._envs = self._draw(key, n), n
        elif info is not None:
            self.looks = self._redraw(key, self.looks, jnp.asarray(info["step"]) == 0)
        noise = jax.random.split(jax.random.fold_in(key, 1), n)
        return self.looks, noise

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
