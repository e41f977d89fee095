"""Export a trained student to ONNX (image + state -> action, ball values) and check parity.

  python scripts/export_onnx.py runs/student --out runs/student/student.onnx
  python scripts/export_onnx.py runs/student --out student_f32.onnx --image-dtype float32

Inputs: ``image`` [N, H, W, 3k] uint8 (or float32 holding 0..255) and ``state`` [N, 93]
float32 (obs["state"]); outputs: ``action`` [N, 18], ``ball`` [N, 7] (alpha probability,
ball - camera, ball - base; base frame, m) and ``alpha_logit`` [N, 1]. After writing,
onnxruntime and JAX are compared on random inputs (max abs difference, must be <= 1e-4).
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
    p.add_argument("student_dir", help="student directory (student.msgpack + config.json)")
    p.add_argument("--out", help="ONNX file to write (default: STUDENT_DIR/student.onnx)")
    p.add_argument("--image-dtype", choices=("uint8", "float32"), default="uint8")
    p.add_argument("--check-batch", type=int, default=8, help="random inputs for the parity check")
    args = p.parse_args(argv)
    p.need(args.check_batch >= 1, f"--check-batch must be >= 1, got {args.check_batch}")
    out = Path(args.out) if args.out else Path(args.student_dir) / "student.onnx"
    missing = [name for name in EXPORT_MODULES if importlib.util.find_spec(name) is None]
    if missing:
        return cli.refuse(PROG, f"{' and '.join(missing)} not installed: {INSTALL}", cli.FAILED)

    from student import export, policy

    try:
        cli.check_output_file(out)
    except cli.OutputError as err:
        return cli.refuse(PROG, err)
    try:
        student = policy.load_student(args.student_dir)
    except policy.CheckpointError as err:
        return cli.refuse(PROG, err, cli.FAILED)
    export.export_onnx(student, out, args.image_dtype)
    diff = export.parity(student, out, args.check_batch, args.image_dtype)
    size = out.stat().st_size
    print(
        f"export_onnx: wrote {out} ({size / 1024:.0f} KiB); onnxruntime vs JAX on "
        f"{args.check_batch} random inputs: max abs diff action {diff['action']:.2e}, "
        f"ball {diff['ball']:.2e}"
    )
    if max(diff.values()) > TOLERANCE:
        return cli.refuse(PROG, f"parity check failed (> {TOLERANCE})", cli.FAILED)
    return 0


if __name__ == "__main__":
    sys.exit(main())
