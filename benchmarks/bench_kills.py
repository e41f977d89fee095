"""SIGKILL writers at random moments, then check what is on disk and that a resume goes on.

  python benchmarks/bench_kills.py --trials 200 --json kills.json          # checkpoints, shards
  python benchmarks/bench_kills.py --trials 0 --dagger-trials 8 --dataset DATA --teacher DIR \\
      --student-args "network.latent_size=32 ..."                         # DAgger rounds (slow)

teacher: a forked child loops ``teacher.checkpoint.save_checkpoint`` of a real training
  state (the one in --source, default data/teacher): config.json, env_state.msgpack and
  checkpoint.msgpack through ``atomic_write``, iteration after iteration; it is killed after
  a random delay. Then the checkpoint must load, hold the very arrays saved and the
  iteration the child last reported (or the one after, killed between the rename and the
  report); the env state must match it or be one iteration ahead (killed between its rename
  and the checkpoint's: a resume then restarts the envs, and says so); temporary files left
  by a kill must never be read, and the next write of the file removes them.
shards: a forked child runs ``student.collect.collect`` (shards + manifest, the real resume
  logic) with a stand-in rollout of seeded random frames, resuming the directory the last
  child left. Then the manifest must read, every shard it lists must pass its sha256 and
  hold the frames of its index; a shard written but not yet listed is collected again. At
  the end the directory is completed and compared, shard by shard, with a run never killed.
dagger: ``scripts/distill_student.py`` as a subprocess (--dataset, --teacher and
  --student-args), killed at a random moment of its DAgger rounds, then ``--resume``d; the
  resumed student must equal, array for array, the one of the same command never killed.

Each kill comes a random delay (up to --max-delay) after the child's first finished write.
Children are forked from this process before it runs any JAX computation, so each trial
costs milliseconds, not an interpreter start.
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from pentapede import cli

PROG = "bench_kills.py"
ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None):
    p = cli.Parser(__doc__, prog=PROG)
    p.add_argument("--trials", type=int, default=50, help="kills of each fast writer")
    p.add_argument("--work", default="/tmp/pentapede_kills", help="scratch directory")
    p.add_argument("--source", default=str(ROOT / "data" / "teacher"), help="teacher run")
    p.add_argument("--max-delay", type=float, default=0.2, help="longest delay before a kill, s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the counts here")
    p.add_argument("--dagger-trials", type=int, default=0, help="kills of a distillation")
    p.add_argument("--dataset", help="dagger: image dataset")
    p.add_argument("--teacher", help="dagger: the teacher that labelled it")
    p.add_argument("--student-args", default="", help="dagger: more distill_student.py args")
    args = p.parse_args(argv)
    p.need(args.trials >= 0 and args.dagger_trials >= 0, "--trials must be >= 0")
    p.need(args.max_delay > 0, f"--max-delay must be > 0 s, got {args.max_delay}")
    p.need(
        not args.dagger_trials or bool(args.dataset and args.teacher),
        "--dagger-trials needs --dataset and --teacher",
    )
    p.need_output(args.work, "--work", directory=True)
    p.need_output(args.json, "--json")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    lock = open(work / ".lock", "w")  # held until this process ends: one run per --work
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return cli.refuse(
            PROG, f"another bench_kills.py is using --work {work}; wait or give another"
        )
    rng = np.random.default_rng(args.seed)
    for name in ("teacher", "shards", "shards_never_killed", "dagger"):
        shutil.rmtree(work / name, ignore_errors=True)  # only what this script makes
    results = {}
    if args.trials:
        results["teacher"] = teacher_trials(Path(args.source), work / "teacher", args, rng)
        print(f"teacher checkpoints: {json.dumps(results['teacher'])}", flush=True)
        results["shards"] = shard_trials(work / "shards", args, rng)
        print(f"image shards: {json.dumps(results['shards'])}", flush=True)
    if args.dagger_trials:
        results["dagger"] = dagger_trials(work / "dagger", args, rng)
        print(f"dagger rounds: {json.dumps(results['dagger'])}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    failed = sum(r.get("failed", 0) for r in results.values())
    return cli.FAILED if failed else 0


# ------------------------------------------------------------------------ fork and kill
def fork_and_kill(child_fn, delay: float) -> list[str]:
    """Fork a child running ``child_fn(report)``, SIGKILL it ``delay`` s after its first
    report (its first finished write: so every kill finds something committed, however
    loaded the machine); the lines it reported (``report(line)``) before it died."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        os.close(read_fd)
        try:
            child_fn(lambda line: os.write(write_fd, (line + "\n").encode()))
        finally:
            os._exit(0)
    os.close(write_fd)
    with os.fdopen(read_fd) as f:
        lines = [f.readline().rstrip("\n")]  # blocks until the first report
        time.sleep(delay)
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        return lines + f.read().splitlines()


def temporaries(directory: Path) -> list[Path]:
    """The ``atomic_write`` temporary files in ``directory`` (left by killed writers)."""
    return sorted(directory.glob(".*.tmp")) if directory.is_dir() else []


# ----------------------------------------------------------------------------- teacher
def teacher_trials(source: Path, out: Path, args, rng) -> dict:
    from teacher import checkpoint

    saved = checkpoint.load_checkpoint(source)
    env_leaves = _env_leaves(source)
    template = [np.zeros_like(x) for x in env_leaves]
    source_leaves = _leaves(saved.training_state)
    batch = saved.config.train.num_envs * saved.config.train.horizon
    out.mkdir(parents=True, exist_ok=True)
    counts = Counter(trials=0, failed=0)
    committed = 0  # the iteration on disk (0: none yet)

    def child(report, start):
        for i in range(start, 1 << 30):
            steps = saved.counters["env_steps"] + (i - saved.counters["iteration"]) * batch
            counters = {**saved.counters, "iteration": i, "env_steps": steps}
            checkpoint.save_checkpoint(
                out, saved.config, saved.training_state, counters, saved.meta, env_leaves
            )
            report(str(i))

    for _ in range(args.trials):
        start = max(committed, saved.counters["iteration"]) + 1
        delay = rng.uniform(0, args.max_delay)
        lines = fork_and_kill(lambda report, start=start: child(report, start), delay)
        reported = int(lines[-1]) if lines else committed
        counts["trials"] += 1
        counts["killed_inside_a_write"] += bool(temporaries(out))
        verdict = check_teacher_dir(out, source_leaves, template, reported, committed)
        counts[verdict] += 1
        counts["failed"] += verdict.startswith("FAILED")
        if (out / checkpoint.CHECKPOINT).exists() and not verdict.startswith("FAILED"):
            committed = checkpoint.load_checkpoint(out).counters["iteration"]
    counts["temporaries_left_by_the_last_kill"] = len(temporaries(out))
    # One more save, as a resume's next one, removes what the kills left. (A kill between
    # setting the env state aside and writing the new one leaves no env_state.msgpack, so
    # rewriting only the files that exist would keep that file's temporary.)
    if (out / checkpoint.CHECKPOINT).exists():
        last = checkpoint.load_checkpoint(out)
        checkpoint.save_checkpoint(
            out, last.config, last.training_state, last.counters, last.meta, env_leaves
        )
    counts["temporaries_after_one_more_write"] = len(temporaries(out))
    counts["last_iteration"] = committed
    return dict(counts)


def _env_leaves(source: Path) -> list[np.ndarray]:
    """The env-state arrays of ``source`` (its env_state.msgpack), or stand-ins if it has none."""
    import flax.serialization

    from teacher import checkpoint

    path = source / checkpoint.ENV_STATE
    if not path.is_file():
        return [np.arange(1000 * (i + 1), dtype=np.float32) for i in range(4)]
    raw = flax.serialization.msgpack_restore(path.read_bytes())["leaves"]
    return [np.asarray(raw[str(i)]) for i in range(len(raw))]


def _leaves(tree) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def check_teacher_dir(out: Path, source_leaves, template, reported: int, committed: int) -> str:
    """One trial's verdict: what a resume would find in ``out``."""
    from teacher import checkpoint

    if not (out / checkpoint.CHECKPOINT).exists():
        return "nothing_committed_yet" if committed == 0 else "FAILED: checkpoint gone"
    try:
        ckpt = checkpoint.load_checkpoint(out)
    except checkpoint.CheckpointError as e:
        return f"FAILED: {e}"
    iteration = ckpt.counters["iteration"]
    if not reported <= iteration <= reported + 1:
        return f"FAILED: iteration {iteration}, the child reported {reported}"
    leaves = _leaves(ckpt.training_state)
    if len(leaves) != len(source_leaves) or not all(
        np.array_equal(a, b) for a, b in zip(leaves, source_leaves, strict=True)
    ):
        return "FAILED: the arrays differ from those saved"
    try:
        checkpoint.load_env_state(out, template, iteration)
    except checkpoint.CheckpointError as e:
        if f"is from iteration {iteration + 1}" in str(e):
            return "intact_env_state_one_ahead"  # resume restarts the envs, with a warning
        return f"FAILED: {e} ({sorted(p.name for p in out.iterdir())})"
    return "intact_exact_resume"


# ------------------------------------------------------------------------------ shards
class StandInCollector:
    """``student.collect.Collector``'s interface with seeded random frames (no MJX)."""

    def __init__(self, num_shards: int):
        from pentapede.config import EnvConfig
        from student.collect_config import CollectConfig

        self.config = CollectConfig(
            num_shards=num_shards,
            num_envs=16,
            steps_per_shard=4,
            render_every=1,
            width=64,
            height=64,
            workers=1,
        )
        self.env = type("Env", (), {"config": EnvConfig()})()
        self.matmul_precision = "default"

    def rollout_shard(self, index: int, renderer=None) -> dict[str, np.ndarray]:
        n, c = self.config.frames_per_shard, self.config
        rng = np.random.default_rng(index)
        return {
            "images": rng.integers(0, 256, (n, c.height, c.width, 3), np.uint8),
            # the ball's pixels, bits packed along the rows (dataset format 2)
            "ball_mask": np.packbits(rng.random((n, c.height, c.width)) < 0.01, axis=-1),
            "state": rng.standard_normal((n, 93), np.float32),
            "ball": rng.standard_normal((n, 7), np.float32),
            "action": rng.standard_normal((n, 18), np.float32),
            "episode": np.arange(n, dtype=np.int64) + index * n,
            "step": np.zeros(n, np.int32),
        }


def _collect(out: Path, num_shards: int, progress_fn) -> dict:
    from student.collect import collect

    stand_in = StandInCollector(num_shards)
    return collect(out, stand_in, "0" * 64, {}, renderer=object(), progress_fn=progress_fn)


def shard_trials(out: Path, args, rng) -> dict:
    from student import dataset

    counts = Counter(trials=0, failed=0)

    def child(report):  # reports each shard once it is in the manifest
        _collect(out, 1 << 20, lambda line: report(line) if ": shard " in line else None)

    for _ in range(args.trials):
        lines = fork_and_kill(child, rng.uniform(0, args.max_delay))
        counts["trials"] += 1
        counts["killed_inside_a_write"] += bool(temporaries(out))
        done = sum(1 for line in lines if ": shard " in line)
        verdict = check_shard_dir(out, done)
        counts[verdict] += 1
        counts["failed"] += verdict.startswith("FAILED")
    listed = len(dataset.read_manifest(out)["shards"]) if (out / dataset.MANIFEST).exists() else 0
    total = listed + 2
    resumed = _collect(out, total, lambda line: None)
    fresh = _collect(out.with_name(out.name + "_never_killed"), total, lambda line: None)
    same = [a["sha256"] for a in resumed["shards"]] == [b["sha256"] for b in fresh["shards"]]
    counts["shards_at_the_end"] = len(resumed["shards"])
    counts["resumed_equals_never_killed"] = int(same and resumed["complete"])
    counts["failed"] += not same
    counts["temporaries_after_the_resume"] = len(temporaries(out))
    return dict(counts)


def check_shard_dir(out: Path, reported: int) -> str:
    """One trial's verdict: the manifest and every shard it lists, as a resume reads them."""
    from student import dataset

    if not (out / dataset.MANIFEST).exists():
        return "nothing_committed_yet"
    try:
        manifest = dataset.read_manifest(out)
        for entry in manifest["shards"]:
            dataset.verify_shard(out, entry)
            arrays = dataset.load_shard(out / entry["file"])
            expected = StandInCollector(1).rollout_shard(entry["index"])
            if not all(np.array_equal(arrays[k], expected[k]) for k in expected):
                return f"FAILED: {entry['file']} holds other frames"
    except dataset.DatasetError as e:
        return f"FAILED: {e}"
    listed = {e["file"] for e in manifest["shards"]}
    orphans = [p for p in out.glob("shard_*.npz") if p.name not in listed]
    if orphans:
        return "intact_a_shard_written_not_listed"  # collected again on resume
    return "intact"


# ------------------------------------------------------------------------------ dagger
def dagger_trials(work: Path, args, rng) -> dict:
    """Kill real distillations at random moments of their DAgger rounds, resume each and
    compare it with the same run never killed."""
    from student import policy

    work.mkdir(parents=True, exist_ok=True)
    base = [
        sys.executable,
        str(ROOT / "scripts" / "distill_student.py"),
        args.dataset,
        "--teacher",
        args.teacher,
        *shlex.split(args.student_args),
    ]
    reference = work / "never_killed"
    proc = _start([*base, "--out", str(reference)])
    rounds_s = _after_first_checkpoint(proc, reference)
    proc.wait()
    rounds_s = time.monotonic() - rounds_s  # the DAgger rounds' share of the run
    if proc.returncode:
        raise RuntimeError(f"{shlex.join(base)} failed with status {proc.returncode}")
    expected = policy.load_student(reference)
    counts = Counter(trials=0, failed=0)
    for trial in range(args.dagger_trials):
        out = work / f"trial_{trial:03d}"
        proc = _start([*base, "--out", str(out)])
        first = _after_first_checkpoint(proc, out)
        deadline = first + rng.uniform(0, rounds_s)
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        killed = proc.poll() is None
        if not killed:  # the rounds were faster than timed (a warmer compile cache, less load)
            rounds_s = min(rounds_s, time.monotonic() - first)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        counts["trials"] += 1
        counts["killed_in_the_rounds" if killed else "finished_before_the_kill"] += 1
        try:
            policy.load_student(out)
        except policy.CheckpointError:
            counts["failed"] += 1
            continue
        _run([sys.executable, str(ROOT / "scripts" / "distill_student.py"), "--resume", str(out)])
        resumed = policy.load_student(out)
        same = all(
            np.array_equal(a, b)
            for a, b in zip(_leaves(resumed.params), _leaves(expected.params), strict=True)
        )
        same &= resumed.config["counters"] == expected.config["counters"]
        counts["resumed_equals_never_killed" if same else "FAILED: resumed differs"] += 1
        counts["failed"] += not same
    counts["dagger_rounds_seconds"] = round(rounds_s)
    return dict(counts)


def _start(command: list[str]) -> subprocess.Popen:
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _after_first_checkpoint(proc: subprocess.Popen, out: Path) -> float:
    """Wait for the student saved after behaviour cloning (or the end); return the time."""
    from student import policy

    while not policy.is_student_dir(out) and proc.poll() is None:
        time.sleep(0.05)
    return time.monotonic()


def _run(command: list[str]) -> None:
    proc = subprocess.run(command, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{shlex.join(command)} failed: {proc.stderr.strip()[-2000:]}")


if __name__ == "__main__":
    sys.exit(main())
