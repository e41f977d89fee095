"""Faults and bad input (issue #15): every script refuses a bad value in one line, status 2,
before it writes, loads or compiles anything; a disk that refuses writes, a truncated shard,
a checkpoint of another network and a directory of the wrong kind each end in one line that
says what to do; SIGKILLed writers leave the last checkpoint or shard intact, and a resume
goes on from it.

The scripts run in this process (``main(argv)``) except where a real process is the point
(a traceback, a file-size limit, SIGKILL); the teacher runs are test_train_teacher.py's.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import pytest
import test_train_teacher

from pentapede import cli
from teacher import checkpoint, trainer
from teacher.overrides import apply_overrides

ROOT = Path(__file__).resolve().parents[1]
TEACHER, STUDENT = ROOT / "data" / "teacher", ROOT / "data" / "student"
SCREEN = ROOT / "experiments" / "teacher_v3_screen.toml"
SWEEP = ROOT / "docs" / "robustness" / "shipped_teacher.json"
tiny_runs = test_train_teacher.tiny_runs  # the session fixture of the training tests


FOLDERS = (ROOT / "scripts", ROOT / "benchmarks")  # the user's commands, the measurements


def script_path(name: str) -> Path:
    """scripts/NAME.py or benchmarks/NAME.py (the names are unique over both)."""
    return next(p for folder in FOLDERS if (p := folder / f"{name}.py").exists())


def script(name: str):
    spec = importlib.util.spec_from_file_location(name, script_path(name))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_main(name: str, argv: list[str]) -> int:
    """A script's ``main(argv)`` in this process: its exit status."""
    try:
        return script(name).main(argv)
    except SystemExit as e:  # argparse and cli.Parser exit
        return e.code


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def real_process(argv: list[str], **kwargs) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        [sys.executable, *argv], capture_output=True, text=True, timeout=600, env=env, **kwargs
    )


@pytest.fixture
def compiles():
    """The JAX traces and compiles that happen while the test runs."""
    seen: list[str] = []

    def listener(name, *args, **kwargs):
        if name.startswith("/jax/core/compile"):
            seen.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)
    yield seen
    jax.monitoring.unregister_event_duration_listener(listener)


# One bad value of each config section of each script: (script, argv, what the line names).
# {out} is a directory, {file} a file in it; neither may exist afterwards.
BAD_VALUES = [
    ("train_teacher", ["--out", "{out}", "env.ball_speed=-1"], "ball_speed must be >= 0"),
    ("train_teacher", ["--out", "{out}", "network.activation=gelu"], "network.activation=gelu"),
    ("train_teacher", ["--out", "{out}", "ppo.gamma=1.5"], "ppo.gamma=1.5: must be in (0, 1]"),
    ("train_teacher", ["--out", "{out}", "train.horizon=0"], "train.horizon=0: must be >= 1"),
    ("train_teacher", ["--out", "{out}", "--max-minutes", "0"], "--max-minutes must be > 0"),
    ("train_teacher", ["--out", "{out}", "--max-iterations", "x"], "invalid int value: 'x'"),
    ("bench_train_scaling", ["env.fov_deg=180"], "fov_deg must be in (0, 180)"),
    ("bench_train_scaling", ["network.actor_hidden=0"], "network.actor_hidden=0"),
    ("bench_train_scaling", ["ppo.minibatch_size=7"], "ppo.minibatch_size=7: must divide"),
    ("bench_train_scaling", ["train.num_envs=0"], "train.num_envs=0"),
    ("bench_train_scaling", ["--iterations", "0"], "--iterations must be >= 1"),
    ("distill_student", ["{out}/d", "--out", "{out}", "network.conv_kernel=4"], "conv_kernel"),
    ("distill_student", ["{out}/d", "--out", "{out}", "train.learning_rate=0"], "learning_rate"),
    ("distill_student", ["{out}/d", "--out", "{out}", "dagger.beta=2"], "beta must be in [0, 1]"),
    ("distill_student", ["{out}/d", "--out", "{out}", "--bc-steps", "-1"], "bc_steps must be"),
    ("distill_student", ["{out}/d", "--out", "{out}", "train.batch_size=many"], "must be int"),
    ("distill_student", ["--resume", "{out}", "--lr", "1"], "--resume takes the saved run's"),
    ("collect_images", [str(TEACHER), "--out", "{out}", "--render-every", "0"], "render_every"),
    ("collect_images", [str(TEACHER), "--out", "{out}", "--env", "ball_speed=-1"], "ball_speed"),
    ("collect_images", [str(TEACHER), "--out", "{out}", "--env", "speed=1"], "mean push_speed,"),
    ("evaluate", [str(TEACHER), "--env", "episode_seconds=inf"], "must be finite, got inf"),
    ("evaluate", [str(TEACHER), "--check-reference", "--seed", "3"], "leave out ['--seed']"),
    ("evaluate", [str(TEACHER), "--matmul-precision", "tf32"], "invalid choice: 'tf32'"),
    ("evaluate", [str(TEACHER), "--check-reference", "--matmul-precision", "high"], "leave out"),
    ("train_teacher", ["--out", "{out}", "env.episode_seconds=inf"], "must be finite, got inf"),
    ("reward_terms", [str(TEACHER), "--env", "history_length=1.5"], "'1.5' is not a int"),
    # an --out that holds work is never overwritten without being asked (issue 29)
    ("train_teacher", ["--out", str(TEACHER)], "already holds a teacher run; go on with --resume"),
    ("distill_student", ["{out}/d", "--out", str(STUDENT)], "already holds a student"),
    ("distill_student", ["{out}/d", "--out", str(TEACHER)], "already holds a teacher run"),
    ("collect_images", [str(TEACHER), "--out", str(TEACHER)], "holds a teacher run, not images"),
    ("evaluate", [str(TEACHER), "--json", "{file}", "--env", "fov_deg=0"], "fov_deg"),
    ("evaluate", [str(STUDENT), "--json", "{file}", "--env", "history_length=0"], "history_len"),
    ("evaluate", [str(TEACHER), "--json", "{file}", "--episodes", "0"], "--episodes must be"),
    ("evaluate", [str(TEACHER), "--json", "{file}", "--latent", "adapted"], "trained without ROA"),
    ("robustness", [str(TEACHER), "--out", "{file}", "--episodes", "0"], "--episodes must be"),
    ("robustness", [str(TEACHER), "--out", "{file}", "--factors", "mass"], "--factors must be"),
    ("robustness", [str(STUDENT) + "x", "--out", "{file}"], "neither a teacher"),
    ("robustness", [str(TEACHER), "--out", "{file}", "--latent", "adapted"], "without ROA"),
    # eval_video refuses --out in a missing folder first: this row's video is beside {out}
    ("eval_video", [str(TEACHER), "--out", "{out}.mp4", "--env", "ctrl_dt=0"], "ctrl_dt must be"),
    ("eval_video", [str(TEACHER), "--out", "{file}", "--seconds", "0"], "--seconds must be"),
    ("export_onnx", [str(STUDENT), "--out", "{file}", "--check-batch", "0"], "--check-batch"),
    ("bench_env", ["--steps", "0", "--json", "{file}"], "--steps must be >= 1"),
    ("bench_model_variants", ["--repeats", "0", "--json", "{file}"], "--repeats must be"),
    ("bench_render", ["--sizes", "4"], "--sizes must be"),
    ("bench_student", ["--calls", "0", "--json", "{file}"], "--calls must be >= 1"),
    ("bench_kills", ["--max-delay", "0", "--work", "{out}"], "--max-delay must be > 0"),
    ("bench_env_costs", ["--repeats", "0", "--json", "{file}"], "--repeats must be >= 1"),
    ("bench_env_costs", ["--precisions", "tf32", "--json", "{file}"], "'tf32' is none of"),
    ("bench_env_costs", ["--ops", "exact", "--json", "{file}"], "'exact' is none of"),
    ("reward_terms", ["stand", "--num-envs", "0", "--json", "{file}"], "--num-envs must be >= 1"),
    ("reward_terms", [str(TEACHER), "--env", "joint_speed_cap=0"], "joint_speed_cap must be > 0"),
    ("episode_outcomes", [str(TEACHER), "--episodes", "0", "--json", "{file}"], "--episodes must"),
    ("episode_outcomes", [str(TEACHER), "--env", "tree_margin=0"], "tree_margin must be > 0"),
    ("screen_recipes", [str(SCREEN), "--out", "{out}", "--max-minutes", "0"], "--max-minutes must"),
    ("screen_recipes", [str(ROOT / "x.toml"), "--out", "{out}"], "no such screen file"),
    ("evaluate", [str(TEACHER), "--reference", "--episodes", "4"], "--episodes >= 32"),
    ("evaluate", [str(TEACHER), "--reference", "--episodes", "32"], "pass --force"),
    ("bench_raycam", ["--variants", "fast", "--json", "{file}"], "--variants must be of"),
    ("check_raycam", ["--states", "0", "--json", "{file}"], "--states must be >= 1"),
    ("bench_xla_cpu", ["--num-envs", "0", "--json", "{file}"], "--num-envs must be >= 1"),
    ("bench_dagger", ["--size", "8", "--json", "{file}"], "--size must be >= 16"),
    ("bench_copycat", ["{out}/d", "--out", "{out}", "--bc-steps", "0"], "--bc-steps must be >= 1"),
    ("bench_roa_cpu", ["roa.nope=1"], "unknown override 'roa.nope'"),
    ("bench_population", ["--iterations", "0", "--json", "{file}"], "--iterations must be"),
    ("bench_matmul_precision", [str(TEACHER), "--precisions", "tf32"], "'tf32' is none of"),
    ("bench_matmul_precision", [str(TEACHER), "--ops", "exact"], "'exact' is none of"),
    ("bench_matmul_precision", [str(ROOT / "docs"), "--json", "{file}"], "no checkpoint at"),
    ("run_experiments", ["--population", "0", "--pack", "{out}"], "--population must be >= 1"),
    ("run_experiments", ["--root", "{out}", "--steps", "0"], "--steps must be >= 1"),
    ("run_experiments", ["--root", "{out}", "--seeds", "a,b"], "--seeds must be comma-separated"),
    ("run_experiments", ["--root", "{out}", "--steps", "2048"], "is 0 of its 1 iterations"),
    (
        "run_experiments",
        ["--root", "{out}", "--override", "train.total_steps=5"],
        "set by the table",
    ),
    ("run_experiments", ["--root", "{out}", "--override", "env.reward=eq3"], "would replace cell"),
    ("run_experiments", ["--root", "{out}", "--only", "nowhere"], "--only nowhere: "),
    ("run_experiments", ["--root", "{out}", "--unpack", "{file}"], "x.json: no such file"),
    ("run_experiments", ["--root", "{out}", "--unpack", str(ROOT / "README.md")], "not a part of"),
    ("compare_table_evaluations", ["--evals", "{out}"], "out: no such folder"),
    ("compare_table_evaluations", ["--evals", str(ROOT / "docs"), "--label", "gpu"], "no cell has"),
    ("compare_sweeps", [str(ROOT / "README.md")], "README.md is not JSON"),
    ("compare_sweeps", [str(SWEEP), "--name", "old teacher"], "--name takes LABEL=NAME"),
    ("compare_sweeps", [str(SWEEP), "--name", "data/teachr=old"], "no line is labelled"),
    ("training_log", [str(ROOT / "docs")], "holds no metrics.jsonl(.gz): not a teacher run"),
    ("training_log", [str(TEACHER), "--ranges", "3-1"], "--ranges takes FIRST-LAST"),
    ("training_log", [str(TEACHER), "--ranges", "1-3"], "is not an ROA run"),
]


def test_every_script_is_in_the_table():
    """A new script gets its bad values in BAD_VALUES (and its refusals through pentapede.cli)."""
    scripts = {p.stem for folder in FOLDERS for p in folder.glob("*.py")}
    assert scripts == {case[0] for case in BAD_VALUES}


@pytest.mark.parametrize(
    "name, argv, names", BAD_VALUES, ids=[f"{c[0]}-{i}" for i, c in enumerate(BAD_VALUES)]
)
def test_a_bad_value_is_refused_in_one_line(name, argv, names, tmp_path, capsys, compiles):
    out = tmp_path / "out"
    argv = [a.format(out=out, file=out / "x.json") for a in argv]
    assert run_main(name, argv) == cli.BAD_INPUT
    line = one_line(capsys)
    assert line.startswith(f"{name}.py: ") and names in line, line
    assert not out.exists()
    assert compiles == [], "something was traced or compiled before the refusal"


def test_the_issues_command_in_a_real_process(tmp_path):
    """train_teacher.py --preset smoke --out X env.ball_speed=-1: one line, no traceback."""
    out = tmp_path / "X"
    argv = ["--preset", "smoke", "--out", str(out), "env.ball_speed=-1"]
    proc = real_process([str(ROOT / "scripts" / "train_teacher.py"), *argv])
    assert proc.returncode == 2, proc.stderr
    assert (
        proc.stderr.strip() == "train_teacher.py: EnvConfig: ball_speed must be >= 0 m/s, got -1.0"
    )
    assert not out.exists()


# A refusal of each user-facing script, in a fresh process: it answers before JAX or MJX is
# imported (issue 28: an argument error took 8 s, 18-35 s on a loaded machine). A wrong env
# value is checked on the policy's saved config, read without JAX (student.saved_env), and a
# wrong distillation setting on the light student.configs.
FAST_REFUSALS = [
    ("train_teacher", ["--out", "{out}", "env.ball_sped=1"]),
    ("collect_images", [str(TEACHER), "--out", "{out}", "--render-every", "0"]),
    ("collect_images", [str(TEACHER), "--out", "{out}", "--env", "ball_speed=-1"]),
    ("distill_student", ["--resume", "{out}", "--lr", "1"]),
    ("distill_student", ["data/images", "--out", "{out}", "dagger.beta=2"]),
    ("distill_student", ["data/images", "--out", "{out}", "network.activation=tanh"]),
    ("evaluate", [str(TEACHER), "--episodes", "0"]),
    ("evaluate", [str(TEACHER), "--env", "ball_speed=-1"]),
    ("evaluate", [str(STUDENT), "--env", "ball_speed=-1"]),
    ("eval_video", [str(TEACHER), "--out", "{file}", "--seconds", "0"]),
    ("eval_video", [str(STUDENT), "--out", "{file}", "--env", "ball_speed=-1"]),
    ("export_onnx", [str(STUDENT), "--out", "{file}", "--check-batch", "0"]),
    ("robustness", [str(TEACHER), "--out", "{file}", "--episodes", "0"]),
    ("run_experiments", ["--root", "{out}", "--steps", "0"]),
    ("reward_terms", ["stand", "--num-envs", "0"]),
    ("episode_outcomes", [str(TEACHER), "--episodes", "0"]),
    ("screen_recipes", [str(SCREEN), "--out", "{out}", "--max-minutes", "0"]),
    ("compare_sweeps", [str(SWEEP), "--name", "old teacher"]),
    ("training_log", [str(TEACHER), "--ranges", "3-1"]),
]
HEAVY = ("jax", "mujoco.mjx", "flax")
IMPORTS_AFTER = """
import runpy, sys
sys.argv = sys.argv[1:]
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as e:
    print("status", e.code, file=sys.stderr)
print("heavy", [m for m in {heavy!r} if m in sys.modules], file=sys.stderr)
"""


def test_a_metric_without_a_value_says_why():
    """evaluate.py printed "n/a (ball never visible)" for any None, xy_distance's too."""
    line = script("evaluate").metric_line
    assert line("xy_distance", None).endswith("n/a (no episode lasted 5 s)")
    assert line("ball_position_rmse", None).endswith("n/a (the ball was never in the picture)")
    assert line("xy_distance", 0.25).endswith("0.2500")


def test_help_and_argument_refusals_answer_before_jax_loads(tmp_path):
    out = tmp_path / "out"
    code = IMPORTS_AFTER.format(heavy=HEAVY)
    helped = set()
    for name, argv in FAST_REFUSALS:
        path = str(ROOT / "scripts" / f"{name}.py")
        runs = [[a.format(out=out, file=out / "x.json") for a in argv]]
        runs = runs if name in helped else [["--help"], *runs]
        helped.add(name)
        for args in runs:
            proc = real_process(["-c", code, path, *args])
            lines = proc.stderr.strip().splitlines()
            assert lines[-1] == "heavy []", (name, args, proc.stderr)
            status = 0 if args == ["--help"] else cli.BAD_INPUT
            assert lines[-2] == f"status {status}", (name, args, proc.stderr)
    assert not out.exists()


# --------------------------------------------------------------------------- disk faults
def _make_read_only(path: Path) -> None:
    """``path`` refuses new files, for root too (the immutable attribute), or the test skips."""
    path.mkdir()
    path.chmod(0o555)
    if cli._writable(path) and shutil.which("chattr"):
        subprocess.run(["chattr", "+i", str(path)], capture_output=True)
    if cli._writable(path):
        pytest.skip("cannot make a read-only directory here")


@pytest.fixture
def read_only(tmp_path):
    path = tmp_path / "read_only"
    _make_read_only(path)
    yield path
    if shutil.which("chattr"):
        subprocess.run(["chattr", "-i", str(path)], capture_output=True)
    path.chmod(0o755)


READ_ONLY_OUTPUTS = [
    ("train_teacher", ["--out", "{ro}/run"]),
    ("distill_student", ["{ro}/data", "--out", "{ro}/student"]),
    ("collect_images", [str(TEACHER), "--out", "{ro}/images"]),
    ("evaluate", [str(TEACHER), "--json", "{ro}/eval.json"]),
    ("eval_video", [str(TEACHER), "--out", "{ro}/video.mp4"]),
    ("export_onnx", [str(STUDENT), "--out", "{ro}/student.onnx"]),
    ("bench_env", ["--json", "{ro}/bench.json"]),
]


@pytest.mark.parametrize("name, argv", READ_ONLY_OUTPUTS, ids=[c[0] for c in READ_ONLY_OUTPUTS])
def test_a_read_only_output_is_refused_up_front(name, argv, read_only, capsys):
    assert run_main(name, [a.format(ro=read_only) for a in argv]) == cli.BAD_INPUT
    line = one_line(capsys)
    assert "is read-only" in line and "choose another" in line, line
    assert list(read_only.iterdir()) == []


def test_a_full_disk_or_a_file_is_refused_up_front(tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("")
    assert run_main("train_teacher", ["--out", str(tmp_path / "file")]) == cli.BAD_INPUT
    assert "is a file, not a directory" in one_line(capsys)
    assert run_main("train_teacher", ["--out", str(tmp_path / "file" / "run")]) == cli.BAD_INPUT
    assert "is a file; choose another --out" in one_line(capsys)
    usage = shutil.disk_usage(tmp_path)._replace(free=5 << 20)
    monkeypatch.setattr(cli.shutil, "disk_usage", lambda path: usage)
    assert run_main("train_teacher", ["--out", str(tmp_path / "run")]) == cli.BAD_INPUT
    assert "is full (5 MiB free); free some space or choose another --out" in one_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


# Runs a script with writes past a file-size limit failing (EFBIG), as they do on a full disk.
WITH_FILE_SIZE_LIMIT = """
import resource, runpy, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
sys.argv = sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.slow
def test_a_disk_that_fills_mid_run_loses_no_checkpoint(tiny_runs, tmp_path):
    """A real training run whose checkpoint write fails (a 32 kB file-size limit: the write
    fails like one on a full disk): one line that says how to go on, the last checkpoint
    intact, no temporary left; the resume then goes on from it."""
    run = tmp_path / "run"
    shutil.copytree(tiny_runs["b"], run)
    before = (run / checkpoint.CHECKPOINT).read_bytes()
    argv = ["--resume", str(run), "train.total_steps=192", "train.checkpoint_every=1"]
    limit = str(32 << 10)
    train_teacher = str(ROOT / "scripts" / "train_teacher.py")
    proc = real_process(["-c", WITH_FILE_SIZE_LIMIT, limit, train_teacher, *argv])
    assert proc.returncode == cli.FAILED, proc.stdout[-2000:] + proc.stderr[-2000:]
    line = proc.stderr.strip()
    assert "\n" not in line and "Traceback" not in line, line
    assert line.startswith(f"train_teacher.py: cannot write in {run}: File too large"), line
    assert f"--resume {run} (its checkpoint of iteration 4 is intact)" in line, line
    assert (run / checkpoint.CHECKPOINT).read_bytes() == before
    assert not list(run.glob(".*.tmp"))
    cfg = apply_overrides(tiny_runs["cfg"], ["train.total_steps=192"])
    resumed = trainer.train(cfg, run, resume=True, log_fn=None)
    assert [r["iteration"] for r in resumed.history] == [5, 6]


@pytest.mark.slow
def test_a_full_disk_at_the_last_write_keeps_the_result_on_the_screen(tmp_path):
    """reward_terms.py --json past a 1 kB file-size limit (as on a full disk): the table is on
    stdout, one line says the file could not be written, exit 1, no half file (it was a
    traceback after the whole rollout: issue 29)."""
    out = tmp_path / "terms.json"
    argv = ["stand", "--num-envs", "2", "--steps", "5", "--json", str(out)]
    reward_terms = str(ROOT / "scripts" / "reward_terms.py")
    proc = real_process(["-c", WITH_FILE_SIZE_LIMIT, str(1 << 10), reward_terms, *argv])
    assert proc.returncode == cli.FAILED, proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert "Traceback" not in proc.stderr and line.startswith("reward_terms.py: cannot write")
    assert "File too large; the figures are printed above" in line, line
    assert "| alive |" in proc.stdout or "| position |" in proc.stdout
    assert not out.exists() and not list(tmp_path.glob(".terms.json.*"))


# -------------------------------------------------------------------------- input faults
def test_directories_of_the_wrong_kind_are_named(tmp_path, capsys):
    out = str(tmp_path / "out")
    assert run_main("train_teacher", ["--out", out, "--init-from", str(STUDENT)]) == cli.FAILED
    assert "(it is a student: it holds student.msgpack); give a teacher run" in one_line(capsys)
    assert run_main("distill_student", [out, "--out", out, "--init-from", str(TEACHER)]) == 1
    assert "(it is a teacher run: it holds checkpoint.msgpack); give a student" in one_line(capsys)
    assert run_main("distill_student", [out, "--out", out, "--teacher", str(STUDENT)]) == 1
    assert "it is a student" in one_line(capsys)
    # export_onnx takes a teacher too (issue 21): a folder that is neither is refused
    assert run_main("export_onnx", [str(ROOT / "docs"), "--out", f"{out}.onnx"]) == cli.FAILED
    assert "no config.json in" in one_line(capsys)
    assert run_main("collect_images", [str(STUDENT), "--out", out]) == cli.FAILED
    assert "it is a student" in one_line(capsys)
    assert not list(tmp_path.iterdir())


def test_a_truncated_shard_is_named_with_what_to_do(tmp_path, capsys):
    """A dataset (bench_kills' stand-in frames through the real collect()) with one shard cut
    in half: distillation and --verify name the shard and say how to get it back."""
    data = tmp_path / "images"
    script("bench_kills")._collect(data, 2, lambda line: None)
    shard = data / "shard_00001.npz"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    out = tmp_path / "student"
    assert run_main("distill_student", [str(data), "--out", str(out)]) == cli.FAILED
    line = one_line(capsys)
    assert "shard_00001.npz is corrupt" in line and "re-run the collect_images.py command" in line
    assert run_main("collect_images", ["--verify", str(data)]) == cli.FAILED
    assert "shard_00001.npz is corrupt" in one_line(capsys)
    assert not out.exists()


def test_a_teacher_is_evaluated_at_its_training_precision(tiny_runs, tmp_path):
    """evaluate.py runs a new teacher's episodes at its train.matmul_precision, float32, and
    its JSON's provenance says so (the shipped teacher's, trained before the field, runs at
    the default: test_shipped). One evaluation: each precision is a compile of its own."""
    out = tmp_path / "eval.json"
    argv = [str(tiny_runs["b"]), "--episodes", "2", "--seed", "2000", "--json", str(out)]
    assert run_main("evaluate", argv) == 0
    assert json.loads(out.read_text())["provenance"]["device"]["matmul_precision"] == "highest"


@pytest.mark.slow
def test_a_checkpoint_of_another_network_is_refused(tiny_runs, tmp_path, capsys):
    run = str(tiny_runs["b"])
    before = sorted(p.name for p in tiny_runs["b"].iterdir())
    assert run_main("train_teacher", ["--resume", run, "network.actor_hidden=8,8"]) == 1
    line = one_line(capsys)
    assert "holds another network: network.actor_hidden=16,16 there, 8,8 here" in line, line
    assert "use its network (network.* in its config.json) or start a new run" in line
    out = str(tmp_path / "new")
    assert run_main("train_teacher", ["--out", out, "--init-from", run]) == cli.FAILED
    assert "network.actor_hidden=16,16 there, 64,64 here" in one_line(capsys)
    assert sorted(p.name for p in tiny_runs["b"].iterdir()) == before
    assert not (tmp_path / "new").exists()


# ----------------------------------------------------------------------------- kills
@pytest.mark.slow
def test_kills_lose_no_checkpoint_and_no_shard(tiny_runs, tmp_path):
    """benchmarks/bench_kills.py: 8 SIGKILLs at random moments of a loop writing real teacher
    checkpoints (tiny run B's state), 8 of an image collection; every one leaves what the
    last finished write left, and the resumes go on from it."""
    work = tmp_path / "kills"
    argv = ["--trials", "8", "--work", str(work), "--source", str(tiny_runs["b"])]
    proc = real_process([str(script_path("bench_kills")), *argv, "--json", "k.json"],
                        cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads((tmp_path / "k.json").read_text())
    teacher, shards = result["teacher"], result["shards"]
    assert teacher["trials"] == 8 and teacher["failed"] == 0, teacher
    assert teacher["intact_exact_resume"] == 8
    assert teacher["temporaries_after_one_more_write"] == 0
    assert shards["trials"] == 8 and shards["failed"] == 0, shards
    assert shards["resumed_equals_never_killed"] == 1
    # The real trainer resumes from what the last kill left: its iteration, its env state.
    run = work / "teacher"
    iteration = checkpoint.load_checkpoint(run).counters["iteration"]
    steps = checkpoint.load_checkpoint(run).counters["env_steps"]
    cfg = apply_overrides(tiny_runs["cfg"], [f"train.total_steps={steps + 32}"])
    lines: list[str] = []
    resumed = trainer.train(cfg, run, resume=True, log_fn=lines.append)
    assert [r["iteration"] for r in resumed.history] == [iteration + 1]
    assert not any("not exact" in line for line in lines), lines
    assert resumed.resumed_envs == "restored"


def test_an_overwrite_moves_the_old_run_aside_and_deletes_nothing(tmp_path, capsys):
    """--overwrite lets a command replace an --out that holds a run: the run moves to
    OUT.old whole; a second overwrite is refused while OUT.old is there (issue 29)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.msgpack").write_bytes(b"old")
    (run / "metrics.jsonl").write_text("{}\n" * 1286)
    assert cli.holds(run) == "a teacher run" and cli.holds(tmp_path / "none") is None
    with pytest.raises(cli.OutputError, match="already holds a teacher run; go on"):
        cli.refuse_occupied(run, "--out", "go on with --resume")
    cli.refuse_occupied(run, "--out", "go on", overwrite=True)  # allowed
    old = cli.move_aside(run)
    assert old == tmp_path / "run.old" and not run.exists()
    assert (old / "metrics.jsonl").read_text().count("\n") == 1286
    run.mkdir()
    (run / "checkpoint.msgpack").write_bytes(b"newer")
    assert run_main("train_teacher", ["--out", str(run), "--overwrite"]) == cli.BAD_INPUT
    assert "run.old, which exists" in one_line(capsys)
    assert (run / "checkpoint.msgpack").read_bytes() == b"newer"


def test_check_reference_names_what_is_wrong(tmp_path, capsys):
    """--check-reference on a missing folder, a corrupt checkpoint and a corrupt reference:
    each named for what it is (they read "record it with --reference", "recorded for another
    checkpoint" and "Expecting value: line 1 column 1"), exit 1, nothing run (issue 29)."""
    evaluate = script("evaluate")
    assert evaluate.check_reference(tmp_path / "none", log_fn=None) == cli.FAILED
    assert "none: no such folder" in one_line(capsys)
    run = tmp_path / "teacher"
    shutil.copytree(TEACHER, run)
    good = (run / "checkpoint.msgpack").read_bytes()
    (run / "checkpoint.msgpack").write_bytes(good[: len(good) // 2])
    assert evaluate.check_reference(run, log_fn=None) == cli.FAILED
    assert "corrupt checkpoint" in one_line(capsys)
    (run / "checkpoint.msgpack").write_bytes(good)
    (run / "reference.json").write_text("{")
    assert evaluate.check_reference(run, log_fn=None) == cli.FAILED
    line = one_line(capsys)
    assert "reference.json is unreadable" in line and "--reference --force" in line, line
