"""Evaluate a trained policy on N seeded episodes and write the metrics as JSON.

  python scripts/evaluate.py data/teacher --episodes 256 --seed 1000 --json eval.json
  python scripts/evaluate.py data/teacher --env moving_ball=false   # a variant it can drive

The episodes run batched, each once to its end; seeds >= 1000 are never used in
training (held out). Keys: return, in_view, xy_distance (m, after the first 5 s),
direction_error (rad), fall_rate, tree_collision_rate, and more.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from pentapede import evaluation


def parse_env_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"evaluate.py: --env takes key=value, got {item!r}")
        key, value = item.split("=", 1)
        out[key] = json.loads(value.lower()) if value.lower() in ("true", "false") else _number(value)
    return out


def _number(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("policy_dir", help="a teacher run directory (checkpoint.msgpack + config.json)")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--json", help="write the metrics here")
    parser.add_argument("--env", nargs="*", default=[], metavar="KEY=VALUE", help="env overrides")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")

    import teacher
    from teacher.checkpoint import CheckpointError

    try:
        policy = teacher.load_policy(args.policy_dir)
        env = policy.make_env(**parse_env_overrides(args.env))
        policy.check_env(env)
    except (CheckpointError, ValueError, FileNotFoundError) as e:
        sys.exit(f"evaluate.py: {e}")

    print(f"evaluating {args.policy_dir} on {args.episodes} episodes (seed {args.seed})", flush=True)
    t0 = time.perf_counter()
    metrics = evaluation.evaluate(env, lambda s: policy(s.obs), args.episodes, args.seed)
    metrics.update(
        policy_dir=str(Path(args.policy_dir)),
        seed=args.seed,
        env=dict(policy.env_overrides, **parse_env_overrides(args.env)),
        wall_seconds=time.perf_counter() - t0,
    )
    for key in ("return", "in_view", "xy_distance", "direction_error", "fall_rate", "tree_collision_rate"):
        print(f"  {key:20s} {metrics[key]:.4f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(metrics, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
