"""The checkpoints shipped in data/ load with the current code, drive the current env, and
still do as well as the reference figures recorded beside them (reference.json).

A network or env change that the shipped teacher or student no longer fits, or that makes
it worse, fails here, not on a user's machine (the README's first command plays the
shipped teacher).
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from test_faults import script

import teacher
from pentapede import provenance
from pentapede import reference as reference_lib
from student import policy as student_policy
from teacher import export as teacher_export

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data"
EVAL_KEYS = {"episodes", "return", "in_view", "xy_distance", "fall_rate", "tree_collision_rate"}


def _eval(path: Path) -> dict:
    metrics = json.loads(path.read_text())
    assert EVAL_KEYS <= set(metrics), sorted(EVAL_KEYS - set(metrics))
    return metrics


def test_shipped_teacher_loads_and_acts():
    policy = teacher.load_policy(DATA / "teacher")
    env = policy.make_env()
    policy.check_env(env)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    obs = jax.tree.map(lambda x: x[None], state.obs)
    action = np.asarray(policy.policy_fn(obs))
    assert action.shape == (1, env.action_size) and np.isfinite(action).all()
    # it reads the ball: the ball values moved (2 m to the side) move its action
    moved = {**obs, "privileged": obs["privileged"].at[:, :7].set(
        np.array([1.0, 0.0, 2.0, 0.5, 0.0, 2.0, 0.5]))}  # fmt: skip
    assert np.abs(np.asarray(policy.policy_fn(moved)) - action).max() > 1e-3
    assert _eval(DATA / "teacher" / "eval.json")["episodes"] == 256


def test_shipped_roa_teacher_adapts_and_its_onnx_is_its_own():
    """data/teacher-roa (the sim-to-real teacher, stage 3 of the GPU queue): its adapted
    policy acts on the proprioception history alone, the oracle reads the extrinsics, and
    the shipped ONNX file is this checkpoint's adapted policy."""
    adapted = teacher.load_policy(DATA / "teacher-roa", latent="adapted")
    oracle = teacher.load_policy(DATA / "teacher-roa", latent="oracle")
    env = adapted.make_env()
    adapted.check_env(env)
    assert env.config.randomize_dynamics
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    obs = jax.tree.map(lambda x: x[None], state.obs)
    action = np.asarray(adapted(obs))
    assert action.shape == (1, env.action_size) and np.isfinite(action).all()
    other = {**obs, "extrinsics": obs["extrinsics"] + 2.0}
    assert np.array_equal(np.asarray(adapted(other)), action)
    assert not np.array_equal(np.asarray(oracle(other)), np.asarray(oracle(obs)))
    assert teacher_export.parity(adapted, DATA / "teacher-roa" / "teacher.onnx", batch=4) < 1e-4
    sha = provenance.sha256_file(DATA / "teacher-roa" / "checkpoint.msgpack")
    for latent in ("oracle", "adapted"):
        for seed in (2000, 1000):
            metrics = _eval(DATA / "teacher-roa" / f"final_eval_{latent}_{seed}.json")
            assert (metrics["episodes"], metrics["latent"], metrics["seed"]) == (256, latent, seed)
            assert metrics["provenance"]["checkpoint_sha256"] == sha


def test_shipped_experiment_runs_are_their_cells_and_the_docs_their_table(tmp_path, capsys):
    """data/experiments (stage 4 of the GPU queue, shipped in chunks): every shipped run is a
    cell and seed of experiments/cells.toml trained to its budget with that cell's config,
    its policy loads, its evaluation is the table's held-out episodes of its own checkpoint,
    and docs/EXPERIMENTS.md and docs/experiments.json are what --report writes from them."""
    from experiments import cells, run_states

    shipped = DATA / "experiments"
    shutil.copytree(shipped, tmp_path / "data" / "experiments")
    table = cells.load_table(ROOT / "experiments" / "cells.toml")
    layout = run_states.Layout.under(tmp_path)
    done = [s for s in run_states.table_states(table, layout) if s.state == "done"]
    assert {(s.cell, str(s.seed)) for s in done} == {
        (p.parent.name, p.name) for p in shipped.glob("*/*") if p.is_dir()
    }, "data/experiments holds a folder that is no run of the table"
    for s in done:
        ship = layout.ship_dir(s.cell, s.seed)
        cfg = cells.cell_config(table, table.cell(s.cell), s.seed)
        assert teacher.load_policy(ship).config == cfg
        metrics = _eval(ship / "eval.json")
        assert (metrics["episodes"], metrics["seed"]) == (table.eval_episodes, table.eval_seed)
        assert metrics["policy_dir"] == f"data/experiments/{s.cell}/{s.seed}"
        sha = provenance.sha256_file(ship / "checkpoint.msgpack")
        assert metrics["provenance"]["checkpoint_sha256"] == sha
        run = json.loads((ship / "run.json").read_text())
        assert run["env_steps"] >= cfg.train.total_steps
    assert script("run_experiments").main(["--report", "--root", str(tmp_path)]) == 0
    capsys.readouterr()
    md = (tmp_path / "docs" / "EXPERIMENTS.md").read_text()
    assert md == (ROOT / "docs" / "EXPERIMENTS.md").read_text(), "docs/EXPERIMENTS.md is stale"
    # the JSON also says how far the unshipped runs got, from runs/ (not committed)
    got, want = (
        _shipped_part(json.loads(p.read_text()))
        for p in (tmp_path / "docs" / "experiments.json", ROOT / "docs" / "experiments.json")
    )
    assert got == want, "docs/experiments.json is not its data's table"


def test_the_table_on_other_evaluations(tmp_path, capsys):
    """benchmarks/compare_table_evaluations.py: with the shipped evaluations themselves as
    the other files, its second column tests the hypotheses exactly as the table does; a
    file of another checkpoint, or of other episodes, is refused in one line."""
    shipped = sorted((DATA / "experiments").glob("*/*/eval.json"))
    for path in shipped:
        cell, seed = path.parent.parent.name, path.parent.name
        shutil.copy(path, tmp_path / f"{cell}_{seed}_copy_1000.json")
    out = tmp_path / "compare.json"
    argv = ["--evals", str(tmp_path), "--label", "copy", "--json", str(out)]
    assert script("compare_table_evaluations").main(argv) == 0
    capsys.readouterr()
    result = json.loads(out.read_text())
    assert len(result["cells"]) == len(shipped) // 3
    keys = ("name", "p", "p_holm", "verdict", "cell_values", "versus_values")
    assert [{k: h[k] for k in keys} for h in result["copy"]] == [
        {k: h[k] for k in keys} for h in result["shipped"]
    ]
    one = tmp_path / f"{shipped[0].parent.parent.name}_{shipped[0].parent.name}_copy_1000.json"
    metrics = json.loads(one.read_text())
    metrics["provenance"]["checkpoint_sha256"] = "0" * 64
    one.write_text(json.dumps(metrics))
    assert script("compare_table_evaluations").main(argv) == 2
    assert "evaluated another checkpoint than data/experiments/" in capsys.readouterr().err
    metrics["episodes"] = 32
    one.write_text(json.dumps(metrics))
    assert script("compare_table_evaluations").main(argv) == 2
    assert "32 episodes of seed 1000, the table's 256 of seed 1000" in capsys.readouterr().err


def _shipped_part(doc: dict) -> dict:
    """experiments.json without what its unshipped runs' working folders said."""
    for cell in doc["cells"]:
        for run in cell["runs"]:
            if run["state"] != "done":
                run.pop("note", None)
                run["state"] = "not shipped"
    return doc


STUDENTS = ("student", "student-deployable")  # the report's student, the one a robot can run


@pytest.mark.parametrize("name", STUDENTS)
def test_shipped_student_loads_and_acts(name):
    student = student_policy.load_student(DATA / name)
    env = student.make_env()
    student.check_env(env)
    h, w, c = student.network.image_shape
    images = np.zeros((2, h, w, c), np.uint8)
    images[1, h // 3 : h // 2, w // 3 : w // 2, 0::3] = 220  # a red patch (every frame's R)
    state = np.zeros((2, student.network.state_size), np.float32)
    action, ball = student.infer(images, state)
    assert action.shape == (2, env.action_size) and ball.shape == (2, 7)
    assert np.isfinite(np.asarray(action)).all()
    # it reads its pixels: the red patch moves its ball estimate and its action
    assert np.abs(np.asarray(ball[1]) - np.asarray(ball[0])).max() > 1e-3
    assert np.abs(np.asarray(action[1]) - np.asarray(action[0])).max() > 1e-3
    if name == "student-deployable":  # blind to the trees' positions and its true velocity
        assert student.network.state_input == "measured"
        hidden = ~np.asarray(student.network.state_mask, bool)
        assert hidden.sum() == 33
        shifted = state.copy()
        shifted[:, hidden] = 5.0
        assert np.array_equal(np.asarray(student.infer(images, shifted)[0]), np.asarray(action))
    _eval(DATA / name / "eval.json")


@pytest.mark.parametrize("kind", ["teacher", *STUDENTS])
def test_shipped_policy_keeps_its_reference(kind, capsys):
    """Re-evaluated as data/<kind>/reference.json says (a few seeded episodes), the shipped
    policy is within the tolerances recorded there: a physics or code change that breaks it
    fails here. A checkpoint replaced without recording its reference fails too, naming the
    command that records it."""
    status = script("evaluate").check_reference(DATA / kind, log_fn=lambda line: None)
    assert status == 0, capsys.readouterr().err


def test_a_teacher_with_weaker_actions_fails_its_reference():
    """The shipped teacher with its actions scaled by 0.7 (its deterministic action is clipped
    to [-1, 1]: each joint's offset from the stand cut by 30 %) plays its reference's
    episodes and falls below it: the reference (256 episodes, 3 standard errors of a
    difference of means: 11 % of the return) is tight enough to see a policy that got
    worse. Measured on this CPU: 510 against 627 (-19 %; the floor is 567, 4 standard
    errors of the weak teacher's mean away), in view 0.853 against 0.916 (floor 0.888). On
    32 episodes the same weak teacher measured 485 and 573 in two programs (the jitted
    wrapper alone moves the chaotic rollouts): why a reference needs many episodes. The old
    4-episode reference let it pass (issue 32)."""
    evaluate = script("evaluate")
    reference = reference_lib.read(DATA / "teacher")
    directory, kind, policy, env = evaluate.load(DATA / "teacher", reference["env_overrides"])
    weak = dataclasses.replace(policy, policy_fn=jax.jit(lambda obs: 0.7 * policy.policy_fn(obs)))
    metrics = evaluate.run(
        (directory, kind, weak, env),
        reference["episodes"],
        reference["seed"],
        reference["env_overrides"],
        log_fn=lambda line: None,
    )
    problems = reference_lib.compare(reference, metrics)
    assert any(p.startswith("return") for p in problems), (metrics["return"], problems)
    # trained before train.matmul_precision: its episodes run at the default it trained at
    assert metrics["provenance"]["device"]["matmul_precision"] == "default"


def _copy(source: Path, tmp_path: Path) -> Path:
    directory = tmp_path / source.name
    directory.mkdir()
    for f in source.iterdir():
        (directory / f.name).write_bytes(f.read_bytes())
    return directory


@pytest.mark.parametrize("copy", ["top level", "provenance"])
def test_a_reference_of_another_robot_model_is_refused(copy, tmp_path, capsys):
    """--check-reference compares both copies of the model hash a reference was recorded on
    with the current model's, and refuses another robot's before any episode runs, naming
    the full hashes and the command that records it again."""
    evaluate = script("evaluate")
    directory = _copy(DATA / "teacher", tmp_path)
    reference = json.loads((directory / reference_lib.REFERENCE).read_text())
    now = reference["model_hash"]
    assert len(now) == 64 and reference["provenance"]["model_hash"] == now
    if copy == "top level":
        reference["model_hash"] = "0" * 64
    else:
        reference["provenance"]["model_hash"] = "0" * 64
    (directory / reference_lib.REFERENCE).write_text(json.dumps(reference))
    ran = []
    assert evaluate.check_reference(directory, log_fn=ran.append) == 1
    line = capsys.readouterr().err.strip()
    assert "recorded on another robot model" in line and "--reference" in line, line
    assert "0" * 64 in line and now in line, line  # whole hashes, not 12 look-alike characters
    assert ran == [], ran  # nothing was evaluated


def test_a_student_reference_replays_its_renderer(tmp_path, capsys):
    """A reference stores what drew its frames; a student whose default renderer is now
    another is refused before any episode runs (its figures would not be comparable)."""
    evaluate = script("evaluate")
    reference = json.loads((DATA / "student" / reference_lib.REFERENCE).read_text())
    assert reference["frames"] == {"renderer": "raycam", "randomization": "none"}  # student v2
    directory = _copy(DATA / "student", tmp_path)
    reference["frames"]["renderer"] = "gl"
    (directory / reference_lib.REFERENCE).write_text(json.dumps(reference))
    ran = []
    assert evaluate.check_reference(directory, log_fn=ran.append) == 1
    line = capsys.readouterr().err.strip()
    assert "measured on gl frames" in line and "now draws raycam frames" in line, line
    assert ran == [], ran


@pytest.mark.parametrize("kind", ["teacher", *STUDENTS])
def test_shipped_figures_say_what_they_were_measured_on(kind):
    """Each shipped eval.json and reference.json carries the provenance block: the file of
    these very params, and a commit (40 hex digits) and the current robot's model hash, or
    null beside the reason it is stale (issue 28: prose stood where the commit belongs)."""
    robot = provenance.model_hash(teacher.load_policy(DATA / "teacher").make_env().mj_model)
    for name in ("eval.json", "reference.json"):
        doc = json.loads((DATA / kind / name).read_text())
        block = doc["provenance"]
        assert set(block) >= {"commit", "model_hash", "renderer", "checkpoint_sha256", "labels"}
        assert block["checkpoint_sha256"] == provenance.params_sha256(DATA / kind), name
        if block["commit"] is None:
            assert block["model_hash"] is None and len(doc["stale"]) > 40, name
        else:
            assert re.fullmatch(r"[0-9a-f]{40}", block["commit"]), (name, block["commit"])
            assert block["model_hash"] == robot, name
