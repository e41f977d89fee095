"""How the student's image dataset is collected (``student.collect``): its sizes, renderer
and image randomization, checked on construction. Plain data: the script reads its
defaults, and refuses a bad value, before JAX is imported."""

from __future__ import annotations

import dataclasses

from pentapede.camera import randomization_ranges
from pentapede.config import requirement

EPISODE_STRIDE = 1 << 20  # episode id = (shard * num_envs + env) * EPISODE_STRIDE + local count
RENDERERS = ("gl", "raycam")  # CollectConfig.renderer


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """How much to collect and how."""

    num_shards: int = 8
    """Shards to produce; each is one independent seeded rollout."""
    num_envs: int = 256
    """Parallel envs per shard."""
    steps_per_shard: int = 1000
    """Recorded control steps per env and shard (1000 = one 20 s episode at 50 Hz)."""
    render_every: int = 5
    """Keep every k-th control step: a shard holds num_envs * steps_per_shard / k frames."""
    warmup_steps: int = 0
    """Steps rolled (not kept) before recording, so shards do not all start at reset."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to the teacher's action before the env clips it."""
    width: int = 64
    """Image width, px."""
    height: int = 64
    """Image height, px."""
    seed: int = 0
    """Shard i uses jax.random.fold_in(PRNGKey(seed), i)."""
    workers: int = 0
    """Render processes (renderer gl); 0 takes every core of this machine, 1 in-process."""
    renderer: str = "gl"
    """What draws the frames: gl (MuJoCo's OpenGL renderer, on the host) or raycam (the
    ray camera, inside the jitted rollout)."""
    randomization: str = "none"
    """raycam: the image randomization preset
    (``pentapede.camera.randomization_ranges.PRESETS``)."""

    def __post_init__(self):
        need = requirement("CollectConfig")
        need(self.num_shards >= 1, f"num_shards must be >= 1, got {self.num_shards}")
        need(self.num_envs >= 1, f"num_envs must be >= 1, got {self.num_envs}")
        need(self.render_every >= 1, f"render_every must be >= 1, got {self.render_every}")
        need(
            self.steps_per_shard >= self.render_every
            and self.steps_per_shard % self.render_every == 0,
            f"steps_per_shard ({self.steps_per_shard}) must be a positive multiple of "
            f"render_every ({self.render_every})",
        )
        need(
            self.warmup_steps >= 0 and self.warmup_steps % self.render_every == 0,
            f"warmup_steps ({self.warmup_steps}) must be a multiple of render_every",
        )
        need(self.steps_per_shard + self.warmup_steps < EPISODE_STRIDE, "too many steps per shard")
        need(self.action_noise >= 0, f"action_noise must be >= 0, got {self.action_noise}")
        need(self.width >= 1 and self.height >= 1, "width and height must be >= 1")
        need(self.workers >= 0, f"workers must be >= 0, got {self.workers}")
        need(
            self.renderer in RENDERERS,
            f"renderer must be one of {RENDERERS}, got {self.renderer!r}",
        )
        randomization_ranges.check_choice(
            need, self.randomization, self.renderer == "raycam", "renderer raycam"
        )

    @property
    def frames_per_shard(self) -> int:
        return self.num_envs * (self.steps_per_shard // self.render_every)

    def identity(self) -> dict:
        """The fields that define the data (a resumed run must match them)."""
        out = dataclasses.asdict(self)
        for name in ("num_shards", "workers"):  # more shards extend; workers change nothing
            out.pop(name)
        return out
