"""The distillation's settings: the student network's sizes (``NetworkConfig``), behaviour
cloning (``TrainConfig``) and the DAgger rounds (``DaggerConfig``), each checked on
construction. Plain data: a script reads them, and refuses a bad value, before JAX loads;
``student.networks``, ``student.training`` and ``student.dagger`` use them."""

from __future__ import annotations

import dataclasses

import numpy as np

from pentapede.camera import randomization_ranges
from pentapede.config import requirement

# Sizes of the env's observation (pentapede.env; tests pin them equal), spelled out so that
# the network and its export need no MuJoCo.
BALL_SIZE = 7  # alpha, ball - camera (3), ball - base (3)
STATE_SIZE = 93  # obs["state"]: the privileged 100 without the 7 ball values
STATE_INPUTS = ("privileged", "measured")  # NetworkConfig.state_input
ACTION_SIZE = 18
ACTIVATIONS = ("elu", "relu")  # NetworkConfig.activation: student.networks.ACTIVATIONS' keys
BACKENDS = ("host", "device")  # DaggerConfig.backend


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the student network (stored in the checkpoint's config.json)."""

    image_height: int = 64
    """Image height, px."""
    image_width: int = 64
    """Image width, px."""
    frame_stack: int = 1
    """Frames stacked along channels (k); 1 = the current frame only."""
    frame_stride: int = 1
    """Control steps between stacked frames (the dataset's render_every)."""
    conv_channels: tuple[int, ...] = (16, 32, 32, 32)
    """Output channels of each stride-2 conv."""
    conv_kernel: int = 3
    """Square kernel size of every conv (odd; padded by kernel // 2)."""
    latent_size: int = 64
    """Width of the image latent (dense layer after the conv stack)."""
    policy_hidden: tuple[int, ...] = (256, 128)
    """Hidden widths of the MLP over [latent, normalised state]."""
    aux_hidden: int = 64
    """Hidden width of the auxiliary ball head (0: a single linear layer)."""
    activation: str = "elu"
    """Hidden activation: elu or relu."""
    state_size: int = STATE_SIZE
    """Width of obs["state"]."""
    action_size: int = ACTION_SIZE
    """Width of the action."""
    state_clip: float = 10.0
    """Normalised state is clipped to [-clip, clip]."""
    state_input: str = "privileged"
    """What of obs["state"] the network reads: ``privileged``, all of it (the report's
    student: the trees' true positions and the true base velocity too), or ``measured``,
    only what a robot measures (``pentapede.observations.UNMEASURED`` blocks multiplied by 0: the
    deployable student, which must find the trees in its pixels)."""

    def __post_init__(self):
        def need(ok, message):
            if not ok:
                raise ValueError(f"student NetworkConfig: {message}")

        size = f"{self.image_height}x{self.image_width}"
        need(self.image_height >= 8 and self.image_width >= 8, f"images must be >= 8x8, got {size}")
        need(self.frame_stack >= 1, f"frame_stack must be >= 1, got {self.frame_stack}")
        need(self.frame_stride >= 1, f"frame_stride must be >= 1, got {self.frame_stride}")
        for name in ("conv_channels", "policy_hidden"):
            widths = tuple(getattr(self, name))
            need(len(widths) >= 1 and min(widths) >= 1, f"{name} must be widths >= 1, got {widths}")
        need(
            self.conv_kernel >= 1 and self.conv_kernel % 2 == 1,
            f"conv_kernel must be odd and >= 1, got {self.conv_kernel}",
        )
        need(self.latent_size >= 1, f"latent_size must be >= 1, got {self.latent_size}")
        need(self.aux_hidden >= 0, f"aux_hidden must be >= 0 (0: linear), got {self.aux_hidden}")
        need(self.state_clip > 0, f"state_clip must be > 0, got {self.state_clip}")
        need(
            self.state_input in STATE_INPUTS,
            f"state_input must be one of {STATE_INPUTS}, got {self.state_input!r}",
        )
        need(
            self.state_input == "privileged" or self.state_size == STATE_SIZE,
            f"state_input measured needs obs['state'] of {STATE_SIZE}, got {self.state_size}",
        )
        need(
            self.activation in ACTIVATIONS,
            f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}",
        )
        object.__setattr__(self, "conv_channels", tuple(int(c) for c in self.conv_channels))
        object.__setattr__(self, "policy_hidden", tuple(int(c) for c in self.policy_hidden))

    @property
    def state_mask(self) -> np.ndarray:
        """[state_size] float32: 1 where the network reads obs["state"], 0 where it does not."""
        mask = np.ones(self.state_size, np.float32)
        if self.state_input == "measured":
            from pentapede.observations import UNMEASURED, state_slices

            blocks = state_slices()
            for name in UNMEASURED:
                mask[blocks[name]] = 0.0
        return mask

    @property
    def image_channels(self) -> int:
        return 3 * self.frame_stack

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """[H, W, 3k] of one network input."""
        return (self.image_height, self.image_width, self.image_channels)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def differences(self, other: NetworkConfig) -> list[str]:
        """Fields in which ``other`` is another network: params of one don't serve the other.
        ``frame_stride`` counts only where frames are stacked (one frame has no spacing)."""
        a, b = self.to_dict(), other.to_dict()
        if self.frame_stack == other.frame_stack == 1:
            del a["frame_stride"], b["frame_stride"]
        return [k for k in a if a[k] != b[k]]

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"student NetworkConfig: unknown fields {unknown}")
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Behaviour cloning (and the retraining inside DAgger rounds)."""

    bc_steps: int = 20_000
    """Gradient steps of behaviour cloning on the collected dataset."""
    batch_size: int = 256
    """Minibatch size (frames)."""
    learning_rate: float = 3e-4
    """Adam learning rate (constant)."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip."""
    aux_weight: float = 1.0
    """Weight of the auxiliary ball loss (alpha BCE + displacement MSE) against the action MSE."""
    augment: bool = True
    """Image augmentation in the training step."""
    brightness: float = 0.2
    """Brightness gain drawn from [1 - b, 1 + b] per sample."""
    color: float = 0.1
    """Per-channel gain drawn from [1 - c, 1 + c] per sample."""
    max_shift: int = 4
    """Random translation of up to this many pixels (edge-padded crop)."""
    shift_labels: bool = True
    """Re-aim the ball labels with each frame's shift (``student.ball_labels``), so that they
    say where the shifted image shows the ball; False keeps them as drawn (each shift is
    then label noise: 0.2 m at 2 m for 4 px of a 64 px frame). Either way the ball's
    visibility is counted in the shifted frame."""
    prev_action_dropout: float = 0.0
    """Share of training samples whose ``prev_action`` input is blanked (set to its running
    mean, 0 after normalisation), so that the student cannot copy the teacher's last
    action instead of reading the image; 0 off. Inference always sees it."""
    val_fraction: float = 0.05
    """Share of the dataset's episodes held out for validation."""
    log_every: int = 500
    """Steps between progress lines (and validation)."""
    seed: int = 0
    """Seeds the init, minibatches, augmentation and DAgger rollouts."""

    def __post_init__(self):
        need = requirement("TrainConfig")
        need(self.bc_steps >= 0, f"bc_steps must be >= 0, got {self.bc_steps}")
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}")
        need(self.max_grad_norm > 0, f"max_grad_norm must be > 0, got {self.max_grad_norm}")
        need(self.aux_weight >= 0, f"aux_weight must be >= 0, got {self.aux_weight}")
        need(0 <= self.brightness < 1, f"brightness must be in [0, 1), got {self.brightness}")
        need(0 <= self.color < 1, f"color must be in [0, 1), got {self.color}")
        need(0 <= self.val_fraction < 1, f"val_fraction must be in [0, 1), got {self.val_fraction}")
        need(self.max_shift >= 0, f"max_shift must be >= 0, got {self.max_shift}")
        need(
            0 <= self.prev_action_dropout <= 1,
            f"prev_action_dropout must be in [0, 1], got {self.prev_action_dropout}",
        )
        need(self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}")
        need(self.seed >= 0, f"seed must be >= 0, got {self.seed}")


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """DAgger rounds after behaviour cloning."""

    rounds: int = 0
    """Number of rounds (0: behaviour cloning only)."""
    num_envs: int = 64
    """Envs the student drives in parallel."""
    steps_per_round: int = 500
    """Control steps per env and round (the hand camera is rendered every step)."""
    record_every: int = 0
    """Keep every k-th visited state; 0: the network's frame_stride (the dataset's spacing)."""
    beta: float = 0.5
    """Probability of executing the teacher's action in round 1 (per env and step)..."""
    beta_decay: float = 0.5
    """... multiplied by this each later round (beta_i = beta * decay^(i - 1))."""
    train_steps: int = 5_000
    """Gradient steps on the aggregated data after each round."""
    workers: int = 0
    """Render processes; 0: ``pentapede.camera.gl_renderer.default_workers()``, 1 renders
    in-process."""
    backend: str = "host"
    """host: frames from the OpenGL renderer, samples in host memory (the reference data);
    device: ray-cast frames, a device ring buffer and the gradient steps in jitted loops
    (``student.dagger.device``)."""
    buffer_frames: int = 0
    """device: the ring buffer's capacity, frames; 0: the training samples and every
    round's frames, nothing overwritten (the host backend's aggregate)."""
    randomization: str = "none"
    """device: the ray camera's image randomization (``pentapede.camera.randomization``
    preset), drawn per env at each episode's start."""

    def __post_init__(self):
        need = requirement("DaggerConfig")
        need(self.rounds >= 0, f"rounds must be >= 0, got {self.rounds}")
        need(self.num_envs >= 1, f"num_envs must be >= 1, got {self.num_envs}")
        need(self.steps_per_round >= 1, f"steps_per_round must be >= 1, got {self.steps_per_round}")
        need(self.record_every >= 0, f"record_every must be >= 0, got {self.record_every}")
        need(0 <= self.beta <= 1, f"beta must be in [0, 1], got {self.beta}")
        need(0 <= self.beta_decay <= 1, f"beta_decay must be in [0, 1], got {self.beta_decay}")
        need(self.train_steps >= 0, f"train_steps must be >= 0, got {self.train_steps}")
        need(self.workers >= 0, f"workers must be >= 0, got {self.workers}")
        need(self.backend in BACKENDS, f"backend must be one of {BACKENDS}, got {self.backend!r}")
        need(self.buffer_frames >= 0, f"buffer_frames must be >= 0, got {self.buffer_frames}")
        randomization_ranges.check_choice(
            need, self.randomization, self.backend == "device", "backend device"
        )

    def beta_of(self, round_index: int) -> float:
        """beta of round ``round_index`` (1-based)."""
        return self.beta * self.beta_decay ** (round_index - 1)
