"""Export a trained student, or a teacher, to ONNX and check parity with JAX.

  python scripts/export_onnx.py runs/student --out runs/student/student.onnx
  python scripts/export_onnx.py runs/student --out student_f32.onnx --image-dtype float32
  python scripts/export_onnx.py runs/teacher-roa --out teacher-roa.onnx   # the adapted policy

Student: inputs ``image`` [N, H, W, 3k] uint8 (or float32 holding 0..255) and ``state``
[N, 93] float32 (obs["state"]); outputs ``action`` [N, 18], ``ball`` [N, 7] (alpha
probability, ball - camera, ball - base; base frame, m) and ``alpha_logit`` [N, 1].
Teacher (``teacher/export.py``): an ROA teacher's adapted policy, what a robot runs, with
inputs ``privileged_without_linvel`` [N, 97] and ``proprio_history`` [N, H * 60] (the
extrinsics are not an input); a plain teacher's with its observation; output ``action``
[N, 18]. After writing, onnxruntime and JAX are compared on random inputs (max abs
difference, <= 1e-4).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from pentapede import cli

PROG = "export_onnx.py"
TOLERANCE = 1e-4
EXPORT_MODULES = ("onnx", "onnxruntime")  # what the export and its parity check import
INSTALL = 'pip install -e ".[export]" (onnx, onnxruntime)'


def main(argv=None) -> int:
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument(
        "policy_dir",
        help="a student directory (student.msgpack + config.json) or a teacher's "
        "(checkpoint.msgpack + config.json)",
    )
    p.add_argument("--out", help="ONNX file to write (default: POLICY_DIR/student.onnx or "
                   "teacher.onnx)")  # fmt: skip
    p.add_argument("--image-dtype", choices=("uint8", "float32"), default="uint8",
                   help="student only")  # fmt: skip
    p.add_argument("--check-batch", type=int, default=8, help="random inputs for the parity check")
    args = p.parse_args(argv)
    p.need(args.check_batch >= 1, f"--check-batch must be >= 1, got {args.check_batch}")
    missing = [name for name in EXPORT_MODULES if importlib.util.find_spec(name) is None]
    if missing:
        return cli.refuse(PROG, f"{' and '.join(missing)} not installed: {INSTALL}", cli.FAILED)

    from student import policy

    is_student = policy.is_student_dir(args.policy_dir)
    default = "student.onnx" if is_student else "teacher.onnx"
    out = Path(args.out) if args.out else Path(args.policy_dir) / default
    try:
        cli.check_output_file(out)
    except cli.OutputError as err:
        return cli.refuse(PROG, err)
    if is_student:
        return _export_student(args, out)
    return _export_teacher(args, out)


def _export_student(args, out: Path) -> int:
    from student import export, policy

    try:
        student = policy.load_student(args.policy_dir)
    except policy.CheckpointError as err:
        return cli.refuse(PROG, err, cli.FAILED)
    export.export_onnx(student, out, args.image_dtype)
    diff = export.parity(student, out, args.check_batch, args.image_dtype)
    return _report(out, args.check_batch, f"action {diff['action']:.2e}, ball {diff['ball']:.2e}",
                   max(diff.values()))  # fmt: skip


def _export_teacher(args, out: Path) -> int:
    import teacher
    from teacher import checkpoint, export

    try:
        roa = checkpoint.read_config(args.policy_dir).roa.enabled
        policy = teacher.load_policy(args.policy_dir, latent="adapted" if roa else "oracle")
    except teacher.CheckpointError as err:
        return cli.refuse(PROG, err, cli.FAILED)
    export.export_onnx(policy, out)
    diff = export.parity(policy, out, args.check_batch)
    what = "adapted ROA teacher" if roa else "teacher"
    return _report(out, args.check_batch, f"action {diff:.2e} ({what})", diff)


def _report(out: Path, batch: int, diffs: str, worst: float) -> int:
    size = out.stat().st_size
    print(
        f"export_onnx: wrote {out} ({size / 1024:.0f} KiB); onnxruntime vs JAX on "
        f"{batch} random inputs: max abs diff {diffs}"
    )
    if worst > TOLERANCE:
        return cli.refuse(PROG, f"parity check failed (> {TOLERANCE})", cli.FAILED)
    return 0


if __name__ == "__main__":
    sys.exit(main())
