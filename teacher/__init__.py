"""PPO teacher for Pentapede: trains on the privileged state in MJX.

Public API:
  make_config(preset, overrides) -> Config       teacher/presets.py: smoke, paper, fast, ...
  train(cfg, out_dir, ...) -> TrainResult         the training loop
  load_policy(dir, env=None) -> TeacherPolicy     deterministic policy_fn(obs) -> [B, 18]
"""

from pentapede.lazy_names import module_getattr

_LAZY = {  # name: its module, loaded on first use (PEP 562): a script's refusals skip JAX
    "CheckpointError": "teacher.checkpoint",
    "CheckpointMismatchError": "teacher.checkpoint",
    "Config": "teacher.config",
    "ConfigError": "teacher.config",
    "apply_overrides": "teacher.overrides",
    "make_config": "teacher.presets",
    "TeacherPolicy": "teacher.policy",
    "load_policy": "teacher.policy",
    "TrainingDiverged": "teacher.trainer",
    "TrainResult": "teacher.trainer",
    "train": "teacher.trainer",
}
__all__ = sorted(_LAZY)

__getattr__ = module_getattr(__name__, _LAZY)
