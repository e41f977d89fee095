"""The experiments table (issue #13) on the CPU: the cells file resolves, the interval
maths on known numbers, a tiny 2-cell x 2-seed table end to end (JSON, markdown, plot,
shipped policies that evaluate.py's loader reads), each population member against the
same seed trained alone, and a resume that skips finished runs and continues a cut one
exactly (through a pack, as onto a fresh machine).

The tiny cells are test_train_teacher's TINY config, so the trainer's compiled iteration
is shared with those tests; cell b differs from a only in its initial learning rate (a
runtime value), so it reuses a's compiled programs through the persistent cache.
"""

import importlib.util
import json
import math
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
import test_train_teacher

import teacher
from teacher import checkpoint, experiment_report, experiments, population, stats, trainer

REPO = Path(__file__).resolve().parents[1]
CELLS = REPO / "experiments" / "cells.toml"
TINY = [
    o
    for o in test_train_teacher.TINY
    if not o.startswith(("train.total_steps", "train.phase1_steps"))
]


def test_cells_resolve_to_valid_configs():
    table = experiments.load_table(CELLS)
    assert table.seeds == (0, 1, 2) and table.eval_seed == 1000 and table.eval_episodes == 256
    assert len(table.cells) == 9
    steps = set()
    for cell in table.cells:
        cfg = experiments.check_cell(table, cell)  # builds the env of both phases
        batch = cfg.train.num_envs * cfg.train.horizon
        assert cfg.train.total_steps == table.total_steps and cfg.train.eval_every == 0
        assert (
            cfg.train.phase1_steps % batch == 0 and 0 < cfg.train.phase1_steps < table.total_steps
        )
        steps.add(experiments.env_steps_per_run(table, cell))
        env = cfg.env
        assert env.get("fixed_camera", False) == cell.name.endswith("fixed"), cell.name
        if cell.name.startswith("open"):
            assert env["obstacles"] is False and env["reward"] == "eq3"
        if cell.name.startswith("trees"):
            assert env["s_dir"] == 0.0 and env["reward"] == "eq2" and env["moving_ball"]
        if cell.name.startswith("occl"):
            assert cfg.preset == "teacher" and env["occlusion"] and env["tree_contact_ends_episode"]
        assert ("mem" in cell.name) == (cfg.train.obs_key == "privileged_history")
        assert cfg.ppo.advantage_mixing == ("mixing" in cell.name)
    assert len(steps) == 1  # one budget for every cell
    names = {c.name for c in table.cells}
    assert all({h.cell, h.versus} <= names for h in table.hypotheses)


def test_bad_cells_refused(tmp_path):
    good = CELLS.read_text()
    for bad, match in [
        (
            good.replace('"env.reward=eq3"]', '"env.reward=eq3", "train.total_steps=5"]', 1),
            "set by the table",
        ),
        (good.replace('versus = "open-fixed"', 'versus = "nowhere"'), "names no cell"),
        (good.replace("seeds = [0, 1, 2]", "seeds = [0, 1000]"), "held out"),
        (good.replace('preset = "fast"', 'preset = "slow"', 1), "preset must be"),
    ]:
        path = tmp_path / "cells.toml"
        path.write_text(bad)
        with pytest.raises(experiments.ExperimentError, match=match):
            experiments.load_table(path)


def test_interval_maths_on_known_numbers():
    # t quantiles: scipy.stats.t.ppf(0.975, df) for these df (integer and Welch-fractional)
    for df, t in [
        (1, 12.706204736174694),
        (2, 4.302652729749462),
        (4, 2.7764451051977934),
        (2.5, 3.5746548420036817),
        (7.3, 2.345066736547703),
        (30, 2.0422724563012378),
    ]:
        assert stats.t_quantile(0.975, df) == pytest.approx(t, rel=1e-10)
    assert stats.t_cdf(-1.3, 3.7) == pytest.approx(0.13433336208631375, rel=1e-10)
    # [1, 2, 3]: mean 2, s = 1, half width t(0.975, 2) / sqrt(3) = 2.4841377...
    iv = stats.mean_interval([1.0, 2.0, 3.0])
    assert (iv.estimate, iv.n, iv.df) == (2.0, 3, 2.0)
    assert iv.half_width == pytest.approx(4.302652729749462 / math.sqrt(3), rel=1e-10)
    assert stats.mean_interval([5.0]).half_width is None and stats.mean_interval([]) is None
    # Welch, [1, 2, 3] - [2, 2.5, 4.5]: -1; se^2 = 1/3 + 1.75/3; df = 3.7230769 (scipy agrees)
    w = stats.welch_interval([1, 2, 3], [2, 2.5, 4.5])
    assert w.estimate == pytest.approx(-1.0) and w.df == pytest.approx(3.723076923076923)
    assert w.half_width == pytest.approx(2.7380663650032373, rel=1e-9)
    assert stats.welch_interval([1, 1], [2, 2]).half_width == 0.0
    assert stats.welch_interval([1], [2, 3]) is None
    # the verdicts: "at least 20 % lower" on xy_distance
    h = experiments.Hypothesis("h", "", "a", "b", "xy_distance", "lower", 0.2)
    assert experiment_report.decide(h, [0.50, 0.52, 0.48], [1.0, 1.02, 0.98])["verdict"] == (
        "supported"  # 0.5 - 0.8 x 1.0 = -0.3, well below 0
    )
    assert experiment_report.decide(h, [0.95, 0.97, 0.93], [1.0, 1.02, 0.98])["verdict"] == (
        "refuted"  # 0.95 - 0.8 = +0.15: closer, but not by 20 %
    )
    assert experiment_report.decide(h, [0.6, 1.0, 0.8], [1.0, 1.02, 0.98])["verdict"] == (
        "not resolved"
    )


def test_time_to_in_view_across_resumed_calls():
    # two calls: time_s restarts at the second (trainer.train's clock); 10 steps an iteration
    times = [5.0, 6.0, 7.0, 20.0, 1.5, 2.5, 3.5]
    in_view = [0.1, 0.5, 0.95, 0.7, 0.95, 0.97, 0.99]
    records = [
        {
            "iteration": i + 1,
            "env_steps": 10 * (i + 1),
            "phase": 1 + (i > 3),
            "time_s": t,
            "train/in_view": v,
        }
        for i, (t, v) in enumerate(zip(times, in_view, strict=True))
    ]
    assert experiments.cumulative_times(records) == [5.0, 6.0, 7.0, 20.0, 21.5, 22.5, 23.5]
    # the running mean over 2 records first reaches 0.9 at the 6th (0.95, 0.97)
    assert experiments.time_to_level(records, "train/in_view", 0.9, 2) == (60, 22.5)
    assert experiments.time_to_level(records, "train/in_view", 0.9, 1) == (30, 7.0)
    assert experiments.time_to_level(records, "train/in_view", 0.999, 2) == (None, None)
    curve = experiments.downsample_curve(records, points=3)
    assert curve["env_steps"] == [20, 50, 70] and curve["phase"] == [1, 2, 2]
    assert curve["train/in_view"][0] == pytest.approx(0.3)
    assert curve["train/reward"] == [None, None, None]


def write_tiny_cells(path: Path) -> Path:
    """Two cells x two seeds, 4 iterations of 8 envs x 4 steps (2 on a still ball), 2
    evaluation episodes; b differs from a in its initial learning rate only."""
    over = json.dumps(TINY)
    path.write_text(f"""
[table]
total_steps = 128
seeds = [0, 1]
eval_seed = 1000
eval_episodes = 2
in_view_level = 0.1
smooth_iterations = 2
overrides = ["train.eval_every=0"]

[[cell]]
name = "a"
title = "tiny a"
group = "tiny"
preset = "smoke"
phase1_share = 0.5
overrides = {over}

[[cell]]
name = "b"
title = "tiny b, another initial learning rate"
group = "tiny"
preset = "smoke"
phase1_share = 0.5
overrides = {json.dumps(TINY + ["ppo.learning_rate=3e-3"])}

[[hypothesis]]
name = "a-vs-b"
claim = "a keeps the ball in view more than b"
cell = "a"
versus = "b"
metric = "in_view"
better = "higher"
""")
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The whole tiny table in one call (populations of 2), and its docs."""
    root = tmp_path_factory.mktemp("tiny")
    table = experiments.load_table(write_tiny_cells(root / "cells.toml"))
    layout = experiments.Layout.under(root / "whole")
    logs: list[str] = []
    states = experiments.run_table(table, layout, population_size=2, log_fn=logs.append)
    docs = experiment_report.write_report(table, layout)
    return {
        "root": root,
        "table": table,
        "layout": layout,
        "states": states,
        "docs": docs,
        "logs": logs,
    }


def test_tiny_table_end_to_end(tiny, capsys):
    layout = tiny["layout"]
    assert [s.state for s in tiny["states"]] == ["done"] * 4
    assert any(line.startswith("K=2 it") for line in tiny["logs"])  # trained as populations
    doc = json.loads((layout.docs / "experiments.json").read_text())
    assert doc["status"] == {**doc["status"], "runs": 4, "done": 4, "complete": True}
    for cell in doc["cells"]:
        assert [r["seed"] for r in cell["runs"]] == [0, 1]
        for r in cell["runs"]:
            assert set(experiments.METRICS) <= set(r["metrics"])
            assert r["metrics"]["episodes"] == 2 and r["metrics"]["seed"] == 1000
            assert r["run"]["env_steps"] == 128 and r["run"]["calls"][0]["population"] == 2
        for m in experiments.METRICS:
            s = cell["summary"][m]
            assert s["n"] == 2 and s["estimate"] == pytest.approx(np.mean(s["values"]))
    (h,) = doc["hypotheses"]
    assert h["verdict"] in ("supported", "refuted", "not resolved")
    md = (layout.docs / "EXPERIMENTS.md").read_text()
    assert "**Status: 4 of 4 runs done** (complete)." in md and "| 1 | `a`: tiny a | 2/2 |" in md
    assert "a keeps the ball in view more than b" in md
    assert (layout.docs / "experiments.png").stat().st_size > 5000
    # a shipped run: the policy alone, tens of kB, which evaluate.py's loader reads
    ship = layout.ship_dir("a", 1)
    assert sorted(p.name for p in ship.iterdir()) == sorted(experiments.SHIPPED)
    assert (ship / "checkpoint.msgpack").stat().st_size < 20_000
    policy = teacher.load_policy(ship)
    env = policy.make_env()
    policy.check_env(env)
    obs = jax.tree.map(lambda x: x[None], jax.jit(env.reset)(jax.random.PRNGKey(0)).obs)
    # the same policy; its arrays as constants (evaluate.py) or as arguments (the table)
    # round differently in the last bits
    np.testing.assert_allclose(
        policy.policy_fn(obs),
        jax.jit(policy.apply_fn)(policy.params, policy.obs_stats, obs),
        rtol=1e-5,
        atol=1e-7,
    )
    spec = importlib.util.spec_from_file_location(
        "experiments_cli", REPO / "scripts/experiments.py"
    )
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    argv = ["--cells", str(tiny["root"] / "cells.toml"), "--root", str(tiny["root"] / "whole")]
    assert cli.main(argv + ["--status"]) == 0
    assert "all done" in capsys.readouterr().out


def test_population_member_equals_alone(tiny, tmp_path):
    """Each member against its seed trained alone by trainer.train: the same numbers up to
    float rounding. Not bitwise: XLA's CPU code for the physics depends on the batch's
    shape (even trainer.train at 8 and at 16 envs differs in the last bits), and the
    contact solver grows those bits; a wrong key or a mixed-up member would differ at O(1)."""
    table, layout = tiny["table"], tiny["layout"]
    cell = table.cell("a")
    alone = {}
    for seed in table.seeds:
        cfg = experiments.cell_config(table, cell, seed)
        alone[seed] = trainer.train(cfg, tmp_path / str(seed), log_fn=None)
    for seed in table.seeds:
        run = layout.run_dir("a", seed)
        log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        ref = alone[seed].history
        assert [r["iteration"] for r in log] == [r["iteration"] for r in ref] == [1, 2, 3, 4]
        for key in ("loss/total", "loss/value", "train/reward", "train/in_view"):
            assert log[0][key] == pytest.approx(ref[0][key], rel=1e-4), key  # one rollout
        mine = jax.tree.leaves(checkpoint.load_checkpoint(run).training_state["params"])
        own = jax.tree.leaves(alone[seed].training_state.params)
        other = jax.tree.leaves(alone[1 - seed].training_state.params)
        dist = [
            sum(
                float(np.sum((np.asarray(a) - np.asarray(b)) ** 2))
                for a, b in zip(mine, ref_leaves, strict=True)
            )
            for ref_leaves in (own, other)
        ]
        assert dist[0] < 1e-3 * dist[1], dist


def test_resume_skips_finished_and_continues_cut_run_exactly(tiny, tmp_path):
    table, whole = tiny["table"], tiny["layout"]
    cut = experiments.Layout.under(tmp_path / "cut")
    for seed in table.seeds:  # cell a was finished by an earlier call
        shutil.copytree(whole.run_dir("a", seed), cut.run_dir("a", seed))
        shutil.copytree(whole.ship_dir("a", seed), cut.ship_dir("a", seed))
    shipped_a = {s: (cut.ship_dir("a", s) / "eval.json").stat().st_mtime_ns for s in table.seeds}
    # a GPU call cut short: a is done and skipped, b's population stops after 1 iteration
    logs: list[str] = []
    states = experiments.run_table(
        table, cut, population_size=2, max_iterations=1, log_fn=logs.append
    )
    assert [s.label for s in states] == ["done", "done", "training 1/4", "training 1/4"]
    assert not any("== a " in line for line in logs)
    assert {s: (cut.ship_dir("a", s) / "eval.json").stat().st_mtime_ns for s in table.seeds} == (
        shipped_a
    )
    # the next call runs on a fresh machine: only the pack carries over
    parts = experiments.pack(table, cut, tmp_path / "out", log_fn=None)
    fresh = experiments.Layout.under(tmp_path / "fresh")
    experiments.unpack(parts, fresh, log_fn=None)
    assert "training 1/4" in experiments.status_text(table, fresh)
    experiments.run_table(table, fresh, population_size=2, log_fn=None)
    for seed in table.seeds:  # b: the whole training state, its evaluation and its log
        got = checkpoint.load_checkpoint(fresh.run_dir("b", seed)).training_state
        want = checkpoint.load_checkpoint(whole.run_dir("b", seed)).training_state
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        got = json.loads((fresh.ship_dir("b", seed) / "eval.json").read_text())
        want = json.loads((whole.ship_dir("b", seed) / "eval.json").read_text())
        assert {m: got[m] for m in experiments.METRICS} == {m: want[m] for m in experiments.METRICS}
        log, ref = (
            [
                json.loads(x)["loss/total"]
                for x in (d.run_dir("b", seed) / "metrics.jsonl").read_text().splitlines()
            ]
            for d in (fresh, whole)
        )
        assert log == ref
    # a run folder that another budget made is refused, not silently retrained
    bigger = experiments.load_table(tiny["root"] / "cells.toml", total_steps=256)
    with pytest.raises(experiments.ExperimentError, match="another config"):
        experiments.run_state(bigger, fresh, bigger.cell("a"), 0)


def test_population_refuses_what_it_cannot_run():
    cfg = test_train_teacher.tiny_config()
    with pytest.raises(teacher.ConfigError, match="distinct"):
        population.check_population([cfg, cfg])
    other = teacher.apply_overrides(cfg, ["train.seed=1", "ppo.learning_rate=1e-2"])
    with pytest.raises(teacher.ConfigError, match="only in train.seed"):
        population.check_population([cfg, other])
    evals = [
        teacher.apply_overrides(cfg, [f"train.seed={s}", "train.eval_every=5"]) for s in (0, 1)
    ]
    with pytest.raises(teacher.ConfigError, match="eval_every"):
        population.check_population(evals)
