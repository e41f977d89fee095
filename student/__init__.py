"""The vision student: a CNN policy on the hand camera's pixels, distilled from the teacher.

Public API:
  networks.NetworkConfig, networks.make_apply_fn     the network and its inference function
  train.distill(dataset_dir, out_dir, ...)            behaviour cloning + DAgger rounds
  load_student(dir) -> StudentPolicy                  .act(images, state), .predict_ball(...)
  export.export_onnx(student, path)                   the inference function as ONNX
  collect / dataset                                   the image dataset (teacher-driven)

Submodules import lazily: ``student.dataset`` and ``student.collect`` need no JAX model code.
"""

from __future__ import annotations

from pentapede.lazy_names import module_getattr

_LAZY = {  # name: its module, loaded on first use (PEP 562)
    "StudentPolicy": "student.policy",
    "load_student": "student.policy",
    "is_student_dir": "student.checkpoint_file",  # light: no JAX
}
__all__ = sorted(_LAZY)
__getattr__ = module_getattr(__name__, _LAZY)
