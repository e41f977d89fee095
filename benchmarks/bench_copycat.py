"""Does the student copy the teacher's last action instead of reading its image (issue 28)?

``obs["state"]`` holds ``prev_action``: in behaviour cloning, and in DAgger while the teacher
drives (beta), that is the teacher's own last action, and the next one is close to it (a
smooth gait). A student can then score well by copying it, and at deployment, where it reads
its own last action, repeat its own mistakes (the copycat problem of imitation learning).
Here, per ``prev_action_dropout`` rate, one student is behaviour-cloned on DATASET (no DAgger
rounds) and scored on the held-out episodes (``TrainConfig.val_fraction``, whole episodes):
its action MSE with the true ``prev_action``, and with ``prev_action`` blanked (its
normaliser's mean, as dropout blanks it). A student that leans on ``prev_action`` loses much
when it is blanked; one that reads its image, little. ``copy_mse`` is the error of copying
itself: the teacher's last action as the prediction.

  python benchmarks/bench_copycat.py runs/copycat_images --out runs/copycat \\
      --bc-steps 2000 --batch-size 128 --dropouts 0,0.5 --json runs/copycat/copycat.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from pentapede import cli

PROG = "bench_copycat.py"


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("dataset", help="an image dataset (collect_images.py)")
    p.add_argument("--out", required=True, help="a folder for the students (one per rate)")
    p.add_argument("--bc-steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--dropouts", default="0,0.5", help="prev_action_dropout rates, comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    p.need(args.bc_steps >= 1, f"--bc-steps must be >= 1, got {args.bc_steps}")
    p.need(args.batch_size >= 1, f"--batch-size must be >= 1, got {args.batch_size}")
    try:
        args.dropouts = [float(x) for x in args.dropouts.split(",")]
    except ValueError:
        p.error(f"--dropouts must be comma-separated numbers, got {args.dropouts!r}")
    p.need(
        all(0 <= r < 1 for r in args.dropouts), f"--dropouts must be in [0, 1), got {args.dropouts}"
    )
    p.need_output(args.out, "--out", directory=True)
    p.need(cli.holds(args.out) is None, f"--out {args.out} is not empty; choose another")
    p.need_output(args.json, "--json")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import numpy as np

    from pentapede import atomic_files
    from student import dataset, policy
    from student import train as train_lib
    from student.configs import DaggerConfig
    from student.samples import split_episodes
    from student.training import PREV_ACTION, TrainConfig

    try:
        data = dataset.load_dataset(args.dataset)
    except dataset.DatasetError as e:
        return cli.refuse(PROG, e, cli.FAILED)
    rows = []
    val_fraction = TrainConfig().val_fraction  # the students' own held-out episodes
    _, val = split_episodes(data["episode"], val_fraction, args.seed)
    images, state, action = data["images"][val], data["state"][val], data["action"][val]
    for rate in args.dropouts:
        cfg = TrainConfig(
            bc_steps=args.bc_steps,
            batch_size=args.batch_size,
            prev_action_dropout=rate,
            seed=args.seed,
            log_every=max(1, args.bc_steps // 4),
        )
        out = Path(args.out) / f"dropout-{rate:g}"
        t0 = time.perf_counter()
        train_lib.distill(args.dataset, out, train_cfg=cfg, dagger_cfg=DaggerConfig(rounds=0))
        student = policy.load_student(out)
        blank = state.copy()
        blank[:, PREV_ACTION] = student.normalizer["mean"][PREV_ACTION]
        row = {"prev_action_dropout": rate, "val_frames": int(len(val))}
        for name, s in (("mse", state), ("mse_blanked", blank)):
            predicted = np.concatenate([
                np.asarray(student.act(images[i : i + 512], s[i : i + 512]))
                for i in range(0, len(val), 512)
            ])  # fmt: skip
            row[name] = float(np.mean((predicted - action) ** 2))
        row["blanked_over_true"] = row["mse_blanked"] / row["mse"]
        row["train_seconds"] = round(time.perf_counter() - t0, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    copy_mse = float(np.mean((data["state"][:, PREV_ACTION] - data["action"]) ** 2))
    zero_mse = float(np.mean(data["action"] ** 2))
    result = {
        "dataset": str(args.dataset),
        "frames": int(len(data["action"])),
        "copy_mse": copy_mse,
        "zero_action_mse": zero_mse,
        "students": rows,
        "command": f"python benchmarks/{PROG} " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": cli.cpu_name(),
    }
    print(f"copying the teacher's last action: mse {copy_mse:.4f}; predicting 0: {zero_mse:.4f}")
    for r in rows:
        print(
            f"dropout {r['prev_action_dropout']:g}: mse {r['mse']:.4f}, prev_action blanked "
            f"{r['mse_blanked']:.4f} (x{r['blanked_over_true']:.2f})"
        )
    if args.json:
        atomic_files.write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
