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


def __getattr__(name):
    if name in ("load_student", "StudentPolicy", "is_student_dir"):
        from student import policy

        return getattr(policy, name)
    raise AttributeError(f"module 'student' has no attribute {name!r}")


__all__ = ["StudentPolicy", "is_student_dir", "load_student"]
