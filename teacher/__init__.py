"""PPO teacher for Pentapede: trains on the privileged state in MJX.

Public API:
  make_config(preset, overrides) -> Config       presets: smoke, paper, fast
  train(cfg, out_dir, ...) -> TrainResult         the training loop
  load_policy(dir, env=None) -> TeacherPolicy     deterministic policy_fn(obs) -> [B, 18]
"""

from teacher.checkpoint import CheckpointError, CheckpointMismatchError
from teacher.config import Config, ConfigError, apply_overrides, make_config
from teacher.policy import TeacherPolicy, load_policy
from teacher.trainer import TrainingDiverged, TrainResult, train

__all__ = [
    "CheckpointError",
    "CheckpointMismatchError",
    "Config",
    "ConfigError",
    "TeacherPolicy",
    "TrainResult",
    "TrainingDiverged",
    "apply_overrides",
    "load_policy",
    "make_config",
    "train",
]
