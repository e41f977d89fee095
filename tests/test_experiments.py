"""The experiments table (issue #13) on the CPU: the cells file resolves, the interval
maths on known numbers, a tiny 2-cell x 2-seed table end to end (JSON, markdown, plot,
shipped policies that evaluate.py's loader reads), each population member against the
same seed trained alone, and a resume that skips finished runs and continues a cut one
exactly (through a pack, as onto a fresh machine).

The tiny cells are test_train_teacher's TINY config, so the trainer's compiled iteration
is shared with those tests; cell b differs from a only in its initial learning rate (a
runtime value), so it reuses a's compiled programs through the persistent cache.
"""

import gzip
import importlib.util
import io
import json
import math
import re
import shutil
import tarfile
from pathlib import Path

import flax.serialization
import jax
import matplotlib.image
import numpy as np
import pytest
import scipy.stats
import test_train_teacher

import teacher
from experiments import (
    cells,
    curves,
    packing,
    report,
    report_markdown,
    report_plot,
    run_states,
    runner,
    stats,
)
from pentapede import provenance
from teacher import (
    checkpoint,
    population,
    population_configs,
    trainer,
)

REPO = Path(__file__).resolve().parents[1]
CELLS = REPO / "experiments" / "cells.toml"
# The training tests' tiny config less what the table sets (budget, evaluations) and their
# 1 s episodes (the cells' evaluations need episodes past 5 s for xy_distance).
TINY = [
    o
    for o in test_train_teacher.TINY
    if not o.startswith(
        (
            "train.total_steps",
            "train.phase1_steps",
            "train.eval_every",
            "train.eval_envs",
            "env.episode_seconds",
        )
    )
]


def test_cells_resolve_to_valid_configs():
    table = cells.load_table(CELLS)
    assert table.seeds == (0, 1, 2) and table.eval_seed == 1000 and table.eval_episodes == 256
    assert len(table.cells) == 9
    steps = set()
    for cell in table.cells:
        cfg = cells.check_cell(table, cell)  # builds the env of both phases
        batch = cfg.train.num_envs * cfg.train.horizon
        assert cfg.train.total_steps == table.total_steps and cfg.train.eval_every == 0
        assert (
            cfg.train.phase1_steps % batch == 0 and 0 < cfg.train.phase1_steps < table.total_steps
        )
        steps.add(cells.env_steps_per_run(table, cell))
        env = cfg.env
        assert env.get("fixed_camera", False) == cell.name.endswith("fixed"), cell.name
        if cell.name.startswith(("open", "trees")):  # the report's cells: only falls end
            assert cfg.preset == "fast" and env["arm_hit_ends_episode"] is False
            assert not env.get("tree_contact_ends_episode", False)
        if cell.name.startswith("open"):
            assert env["obstacles"] is False and env["reward"] == "eq3"
        if cell.name.startswith("trees"):
            assert env["reward"] == "eq2" and env["moving_ball"] and env["obstacles"]
            # the report withheld the direction reward from eye-in-hand and fixed camera
            # only: under mixing it is the arm's whole stream (eq. 2's default 0.005)
            assert env.get("s_dir") == (None if "mixing" in cell.name else 0.0), cell.name
        if cell.name.startswith("occl"):
            assert cfg.preset == "teacher" and env["occlusion"] and env["tree_contact_ends_episode"]
        assert ("mem" in cell.name) == (cfg.train.obs_key == "privileged_history")
        assert cfg.ppo.advantage_mixing == ("mixing" in cell.name)
    assert len(steps) == 1  # one budget for every cell
    hyps = {h.name: h for h in table.hypotheses}
    assert len(hyps) == 8
    # the report's parity claim is tested for equivalence, beside the superiority test
    parity = hyps["eih-trees-parity"]
    assert (parity.cell, parity.versus, parity.metric) == ("trees-eih", "trees-fixed", "return")
    assert parity.better == "equal" and parity.margin == 0.1
    # mixing's reward has the direction term, plain PPO's not: not decided on return
    assert hyps["mixing"].metric == "xy_distance"
    for h in hyps.values():
        if h.metric == "return":  # returns only within one reward
            a, b = (cells.cell_config(table, table.cell(n), 0).env for n in (h.cell, h.versus))
            assert (a["reward"], a.get("s_dir")) == (b["reward"], b.get("s_dir")), h.name


def test_bad_cells_refused(tmp_path):
    good = CELLS.read_text()
    cells.load_table(CELLS)
    table_overrides = '"train.eval_every=0",'
    for bad, match in [
        (
            good.replace('"env.reward=eq3"]', '"env.reward=eq3", "train.total_steps=5"]', 1),
            "set by the table",
        ),
        (good.replace('versus = "open-fixed"', 'versus = "nowhere"'), "names no cell"),
        (good.replace("seeds = [0, 1, 2]", "seeds = [0, 1000]"), "held out"),
        (good.replace('preset = "fast"', 'preset = "slow"', 1), "preset must be"),
        # wrongly typed values: one line naming the key, the type and the value
        (
            good.replace("total_steps = 100_000_000", 'total_steps = "lots"'),
            "table.total_steps must be an integer, got 'lots'",
        ),
        (
            good.replace("seeds = [0, 1, 2]", "seeds = 3"),
            "table.seeds must be a list of integers, got 3",
        ),
        (
            good.replace("phase1_share = 0.5", 'phase1_share = "half"', 1),
            "cell open-eih: phase1_share must be a number, got 'half'",
        ),
        (good.replace("margin = 0.2", "margin = true", 1), "margin must be a number, got True"),
        (
            good.replace(re.search(r"overrides = \[\n  .*?\n\]", good, re.S)[0], 'overrides = "x"'),
            "table.overrides must be a list of strings, got 'x'",
        ),
        # settings that would be silently ignored
        (
            good.replace(table_overrides, table_overrides + ' "train.total_steps=5",'),
            "table.overrides train.total_steps=5: train.total_steps is set by the table",
        ),
        (
            good.replace(table_overrides, table_overrides + ' "env.reward=eq2",'),
            "would replace cell open-eih's own env.reward",
        ),
        (
            good.replace('"env.reward=eq3"]', '"env.reward=eq3", "env.reward=eq2"]', 1),
            "cell open-eih: overrides set env.reward more than once",
        ),
        (
            good.replace('versus = "open-fixed"', 'versus = "open-eih"'),
            "hypothesis 'eih-open' compares open-eih with itself",
        ),
        (
            good.replace('name = "memory-fixed"', 'name = "memory-eih"'),
            "hypothesis names must be distinct: memory-eih twice",
        ),
        (good.replace("margin = 0.1", "margin = 0.0"), 'better = "equal" needs a margin > 0'),
    ]:
        assert bad != good, match
        path = tmp_path / "cells.toml"
        path.write_text(bad)
        with pytest.raises(cells.ExperimentError, match=re.escape(match)):
            cells.load_table(path)
    # a budget whose phase 1 rounds to no iteration (8192 x 24 steps each)
    with pytest.raises(cells.ExperimentError, match="is 0 of its 1 iterations"):
        cells.load_table(CELLS, total_steps=2048)
    with pytest.raises(cells.ExperimentError, match="--override train.seed=3: train.seed"):
        cells.load_table(CELLS, overrides=["train.seed=3"])
    extra = ["train.checkpoint_every=1"]  # an override of the table's own override is fine
    assert cells.load_table(CELLS, overrides=extra).overrides[-1] == extra[0]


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
    # [1, 2, 3]: mean 2, s = 1, half width t(0.975, 2) / sqrt(3) = 2.4841377...; the t
    # follows the n used: 3 values, 2 df
    iv = stats.mean_interval([1.0, 2.0, 3.0])
    assert (iv.estimate, iv.n, iv.df) == (2.0, 3, 2.0) and iv.t == pytest.approx(4.3026527)
    assert iv.half_width == pytest.approx(4.302652729749462 / math.sqrt(3), rel=1e-10)
    two = stats.mean_interval([1.0, 3.0])  # 1 df: t = 12.71, half width 12.71 x sqrt(2)/sqrt(2)
    assert two.t == pytest.approx(12.706204736174694) and two.half_width == pytest.approx(two.t)
    assert stats.mean_interval([5.0]).half_width is None and stats.mean_interval([]) is None
    # all equal: no interval at all, not a zero-width one
    flat = stats.mean_interval([0.25, 0.25, 0.25])
    assert flat.estimate == 0.25 and flat.half_width is None and flat.no_spread
    # Welch, [1, 2, 3] - [2, 2.5, 4.5]: -1; se^2 = 1/3 + 1.75/3; df = 3.7230769, t = -1.0445,
    # two-sided p 0.3593 (scipy.stats.ttest_ind(equal_var=False) agrees)
    w = stats.welch([1, 2, 3], [2, 2.5, 4.5])
    assert w.estimate == pytest.approx(-1.0) and w.df == pytest.approx(3.723076923076923)
    assert w.statistic == pytest.approx(-1.0 / math.sqrt(2.75 / 3), rel=1e-12)
    assert w.p == pytest.approx(0.35928196243567523, rel=1e-9)
    assert w.interval.half_width == pytest.approx(2.7380663650032373, rel=1e-9)
    assert w.interval.t == pytest.approx(stats.t_quantile(0.975, 3.723076923076923))
    # mean(x) - 0.8 mean(y) is Welch on x and 0.8 y: se^2 = 1/3 + 0.64 x 1.75/3
    w8 = stats.welch([1, 2, 3], [2, 2.5, 4.5], scale_y=0.8)
    assert w8.estimate == pytest.approx(2 - 0.8 * 3)
    assert w8.statistic == pytest.approx(-0.4 / math.sqrt((1 + 0.64 * 1.75) / 3), rel=1e-12)
    # one cell without spread: its variance is 0, the other's gives the width (df = 2)
    w1 = stats.welch([1, 1, 1], [2, 2.5, 4.5])
    assert w1.df == pytest.approx(2.0) and w1.interval.half_width == pytest.approx(
        4.302652729749462 * math.sqrt(1.75 / 3), rel=1e-9
    )
    # neither: no test (scipy would say t = -inf, p = 0), no zero-width interval
    none = stats.welch([1, 1, 1], [2, 2, 2])
    assert none.interval is None and none.p is None and "no spread" in none.reason
    assert stats.welch_interval([1, 1], [2, 2]) is None
    assert stats.welch([1], [2, 3]) is None
    # TOST within +- 10 %: x = [198, 202, 200], y = [200, 204, 196] (means 200, 200;
    # variances 4, 16). Lower test, x against 0.9 y: 200 - 180 = 20 over
    # se = sqrt(4/3 + 0.81 x 16/3) = 2.3777, t = 8.41; upper, x against 1.1 y: -20 over
    # sqrt(4/3 + 1.21 x 16/3) = 2.7905, t = -7.17; p = the larger one-sided p
    x, y = [198.0, 202.0, 200.0], [200.0, 204.0, 196.0]
    e = stats.tost(x, y, 0.1)
    se_lo, se_hi = math.sqrt(4 / 3 + 0.81 * 16 / 3), math.sqrt(4 / 3 + 1.21 * 16 / 3)
    assert e.statistics == pytest.approx((20 / se_lo, -20 / se_hi), rel=1e-12)
    df_lo = se_lo**4 / ((4 / 3) ** 2 / 2 + (0.81 * 16 / 3) ** 2 / 2)
    df_hi = se_hi**4 / ((4 / 3) ** 2 / 2 + (1.21 * 16 / 3) ** 2 / 2)
    assert e.dfs == pytest.approx((df_lo, df_hi), rel=1e-12)
    p_lo = scipy.stats.t.sf(20 / se_lo, df_lo)
    p_hi = scipy.stats.t.cdf(-20 / se_hi, df_hi)
    assert e.p == pytest.approx(max(p_lo, p_hi), rel=1e-9) and e.p < 0.01
    assert e.lower_bound == pytest.approx(20 - scipy.stats.t.ppf(0.95, df_lo) * se_lo)
    assert e.upper_bound == pytest.approx(-20 + scipy.stats.t.ppf(0.95, df_hi) * se_hi)
    assert stats.tost([150.0, 250.0, 200.0], y, 0.1).p > 0.2  # equal means, too much spread
    assert stats.tost([200.0] * 3, [200.0] * 3, 0.1).p is None  # no spread: no test
    # Holm: sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 = 0.02, 0.03, 0.06, 0.04, made
    # monotone (0.04 -> 0.06); a hypothesis not tested yet counts as p = 1 in a family of m
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.01, None]) == pytest.approx([0.02, 1.0])
    assert stats.holm([0.6, 0.5]) == pytest.approx([1.0, 1.0])
    # the verdicts: "at least 20 % lower" on xy_distance, a family of one
    h = cells.Hypothesis("h", "", "a", "b", "xy_distance", "lower", 0.2)
    near = [1.0, 1.02, 0.98]
    assert report.decide(h, [0.50, 0.52, 0.48], near)["verdict"] == (
        "supported"  # 0.5 - 0.8 x 1.0 = -0.3, well below 0
    )
    assert report.decide(h, [0.95, 0.97, 0.93], near)["verdict"] == (
        "refuted"  # 0.95 - 0.8 = +0.15: closer, but not by 20 %
    )
    assert report.decide(h, [0.6, 1.0, 0.8], near)["verdict"] == "not resolved"
    # a test significant alone (p < 0.05) whose Holm p in its family is not
    assert report.decide(h, [0.6, 0.7, 0.62], near)["p"] < 0.05
    assert report.decide(h, [0.6, 0.7, 0.62], near, 0.2)["verdict"] == "not resolved"
    # a run whose episodes all ended before 5 s: its xy_distance is None, and the verdict
    # is refused, never decided on the survivors
    refused = report.decide(h, [0.5, None, 0.48], near)
    assert refused["verdict"] == "refused" and refused["p"] is None
    assert report.decide(h, [0.5, 0.5, 0.5], [1.0, 1.0, 1.0])["verdict"] == "no spread"
    eq = cells.Hypothesis("eq", "", "a", "b", "return", "equal", 0.1)
    assert report.decide(eq, x, y)["verdict"] == "equivalent"
    assert report.decide(eq, [150.0, 250.0, 200.0], y)["verdict"] == "not shown equivalent"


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
    assert curves.cumulative_times(records) == [5.0, 6.0, 7.0, 20.0, 21.5, 22.5, 23.5]
    # the running mean over 2 records first reaches 0.9 at the 6th (0.95, 0.97)
    assert curves.time_to_level(records, "train/in_view", 0.9, 2) == (60, 22.5)
    assert curves.time_to_level(records, "train/in_view", 0.9, 1) == (30, 7.0)
    assert curves.time_to_level(records, "train/in_view", 0.999, 2) == (None, None)
    curve = curves.downsample_curve(records, points=3)
    assert curve["env_steps"] == [20, 50, 70] and curve["phase"] == [1, 2, 2]
    assert curve["train/in_view"][0] == pytest.approx(0.3)
    assert curve["train/reward"] == [None, None, None]
    # With calls.jsonl: each call counts its whole wall time (compile and saves included),
    # even when the next call's clock shows no restart: call 1 (iterations 1-2, 30 s) ended
    # with time_s 12, call 2's first record (a compile) reads 25 s. Iterations 5-6 were
    # logged by a call killed before it wrote its line: that stretch counts its last time_s.
    records = [
        {"iteration": i, "env_steps": 10 * i, "time_s": t, "train/in_view": v}
        for i, t, v in [
            (1, 10.0, 0.1),
            (2, 12.0, 0.2),
            (3, 25.0, 0.3),
            (4, 26.0, 0.95),
            (5, 3.0, 0.97),
            (6, 4.0, 0.99),
        ]
    ]
    calls = [
        {"from_iteration": 0, "to_iteration": 2, "wall_s": 30.0},
        {"from_iteration": 2, "to_iteration": 4, "wall_s": 40.0},
    ]
    assert curves.cumulative_times(records, calls) == [10, 12, 55, 56, 73, 74]
    assert curves.run_wall_s(records, calls) == 30 + 40 + 4
    assert curves.time_to_level(records, "train/in_view", 0.9, 2, calls) == (50, 73.0)
    # without the calls the restart at iteration 3 is invisible: 12 s of call 1 are lost
    assert curves.cumulative_times(records)[2:4] == [25, 26]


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

[[hypothesis]]
name = "a-closer"
claim = "a ends closer to the ball than b"
cell = "a"
versus = "b"
metric = "xy_distance"
better = "lower"

[[hypothesis]]
name = "a-equals-b"
claim = "a and b end within 50 % of each other's return"
cell = "a"
versus = "b"
metric = "return"
better = "equal"
margin = 0.5
""")
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The whole tiny table in one call (populations of 2), and its docs."""
    root = tmp_path_factory.mktemp("tiny")
    table = cells.load_table(write_tiny_cells(root / "cells.toml"))
    layout = run_states.Layout.under(root / "whole")
    logs: list[str] = []
    states = runner.run_table(table, layout, population_size=2, log_fn=logs.append)
    docs = report.write_report(table, layout)
    return {
        "root": root,
        "table": table,
        "layout": layout,
        "states": states,
        "docs": docs,
        "logs": logs,
    }


@pytest.mark.slow
def test_tiny_table_end_to_end(tiny, capsys):
    layout = tiny["layout"]
    assert [s.state for s in tiny["states"]] == ["done"] * 4
    assert any(line.startswith("K=2 it") for line in tiny["logs"])  # trained as populations
    doc = json.loads((layout.docs / "experiments.json").read_text())
    assert doc["status"] == {**doc["status"], "runs": 4, "done": 4, "complete": True}
    assert doc["status"]["resumes"] == {}  # each run trained in one call
    assert (
        "- Resumes (a call going on from another's checkpoint): none."
        in (layout.docs / "EXPERIMENTS.md").read_text()
    )
    for cell in doc["cells"]:
        assert [r["seed"] for r in cell["runs"]] == [0, 1]
        assert cell["n"] == 2 and cell["t"] == pytest.approx(12.706204736174694)  # 1 df
        for r in cell["runs"]:
            assert set(cells.METRICS) <= set(r["metrics"])
            assert r["metrics"]["episodes"] == 2 and r["metrics"]["seed"] == 1000
            assert r["metrics"]["gpu_ops"] == "default"  # as the shipped table's were evaluated
            assert r["run"]["env_steps"] == 128 and r["run"]["calls"][0]["population"] == 2
            # the run's wall time is its calls' (one here), not the last logged time_s
            assert r["run"]["wall_s"] == r["run"]["calls"][0]["wall_s"]
        shipped = [
            json.loads((layout.ship_dir(cell["name"], seed) / "eval.json").read_text())
            for seed in (0, 1)
        ]
        for m in cells.METRICS:
            s = cell["summary"][m]
            assert s["n"] == 2 and s["estimate"] == pytest.approx(np.mean(s["values"]))
            assert s["values"] == [e[m] for e in shipped], m  # the runs' own eval.json
        for seed, e in zip((0, 1), shipped, strict=True):  # what each figure was measured on
            ship = layout.ship_dir(cell["name"], seed)
            block = e["provenance"]
            assert block["checkpoint_sha256"] == provenance.sha256_file(ship / "checkpoint.msgpack")
            robot = teacher.load_policy(ship).make_env().mj_model
            assert block["model_hash"] == provenance.model_hash(robot)
            assert block["commit"] == provenance.commit() and block["renderer"] is None
    # each hypothesis against scipy on the shipped values, then Holm over the 3 of them
    hyps = {h["name"]: h for h in doc["hypotheses"]}
    values = {
        (c["name"], m): [r["metrics"][m] for r in c["runs"]]
        for c in doc["cells"]
        for m in cells.METRICS
    }
    raw = []
    for name, metric in [("a-vs-b", "in_view"), ("a-closer", "xy_distance")]:
        a, b = values[("a", metric)], values[("b", metric)]
        assert hyps[name]["cell_values"] == a and hyps[name]["versus_values"] == b
        if len(set(a)) == len(set(b)) == 1:  # no spread (4 iterations: in view 0 throughout)
            assert hyps[name]["p"] is None and hyps[name]["verdict"] == "no spread"
            raw.append(1.0)  # in the family, as Holm counts an untestable hypothesis
            continue
        want = scipy.stats.ttest_ind(a, b, equal_var=False)
        assert hyps[name]["p"] == pytest.approx(want.pvalue, rel=1e-9)
        assert hyps[name]["welch"]["statistic"] == pytest.approx(want.statistic, rel=1e-9)
        raw.append(want.pvalue)
    a, b = values[("a", "return")], values[("b", "return")]
    tost = max(
        scipy.stats.ttest_ind(
            a, [0.5 * v for v in b], equal_var=False, alternative="greater"
        ).pvalue,
        scipy.stats.ttest_ind(a, [1.5 * v for v in b], equal_var=False, alternative="less").pvalue,
    )
    assert hyps["a-equals-b"]["p"] == pytest.approx(tost, rel=1e-9)
    raw.append(tost)
    assert hyps["a-closer"]["p"] is not None  # the rows below need one tested hypothesis
    order = np.argsort(raw)
    holm = np.maximum.accumulate(np.minimum(1, np.asarray(raw)[order] * [3, 2, 1]))
    for rank, i in enumerate(order):
        h = doc["hypotheses"][i]
        if h["p"] is None:
            continue
        assert h["p_holm"] == pytest.approx(holm[rank], rel=1e-9), h["name"]
        if h["better"] == "equal":
            want = "equivalent" if holm[rank] < 0.05 else "not shown equivalent"
        elif holm[rank] >= 0.05:
            want = "not resolved"
        else:
            lower = np.mean(h["cell_values"]) < np.mean(h["versus_values"])
            want = "supported" if lower == (h["better"] == "lower") else "refuted"
        assert h["verdict"] == want, h["name"]
    md = (layout.docs / "EXPERIMENTS.md").read_text()
    assert "**Status: 4 of 4 runs done** (complete)." in md
    assert "| 1 | `a`: tiny a | 2/2 | 2, t = 12.71 |" in md
    h = hyps["a-closer"]
    markdown = report_markdown
    test, tdf = markdown._ci(h["interval"], 2), f"t = {h['welch']['statistic']:.2f} (df "
    p, p_holm = markdown._p(h["p"]), markdown._p(h["p_holm"])
    assert "| a ends closer to the ball than b | `a` vs `b` | xy_distance: cell < versus |" in md
    assert f"| 2 vs 2 | {test} | {tdf}" in md and f"| {p} | {p_holm} | **{h['verdict']}** |" in md
    assert "Holm's step-down correction over all 3 hypotheses" in md
    assert "those may\noverlap while the difference's interval excludes 0" in md
    # the plot: one row (the group) of three panels (80 dpi), in each with data a line of
    # each cell in matplotlib's first two colours, and both in its legend (where the lines
    # coincide, the second hides the first but for its legend)
    png = matplotlib.image.imread(layout.docs / "experiments.png")
    assert png.shape[:2] == (240, 1104)
    curve = json.loads((layout.ship_dir("a", 0) / "curve.json").read_text())
    drawn = 0
    for (key, _), panel in zip(
        report_plot.CURVE_PANELS, np.array_split(png, 3, axis=1), strict=True
    ):
        if all(v is None for v in curve[key]):
            continue
        drawn += 1
        counts = [
            np.all(np.abs(panel[..., :3] - np.asarray(color) / 255) < 0.02, axis=-1).sum()
            for color in ((0x1F, 0x77, 0xB4), (0xFF, 0x7F, 0x0E))
        ]
        assert min(counts) > 10 and sum(counts) > 100, (key, counts)
    assert drawn >= 2  # in view and the return at least
    # a shipped run: the policy alone, tens of kB, which evaluate.py's loader reads
    ship = layout.ship_dir("a", 1)
    assert sorted(p.name for p in ship.iterdir()) == sorted(run_states.SHIPPED)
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
    argv = ["--cells", str(tiny["root"] / "cells.toml"), "--root", str(tiny["root"] / "whole")]
    assert experiments_cli().main(argv + ["--status"]) == 0
    assert "all done" in capsys.readouterr().out


def experiments_cli():
    """scripts/run_experiments.py as a module (its main(argv) runs in this process)."""
    spec = importlib.util.spec_from_file_location(
        "run_experiments", REPO / "scripts/run_experiments.py"
    )
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    return cli


def _distance(a, b) -> float:
    """Squared distance between two pytrees of arrays."""
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return sum(float(np.sum((np.asarray(x, float) - np.asarray(y, float)) ** 2)) for x, y in pairs)


@pytest.mark.slow
def test_population_member_equals_alone(tiny, tmp_path):
    """Each member against its seed trained alone by trainer.train: the same numbers up to
    float rounding, at every iteration and in every part of the state. Not bitwise: XLA's
    CPU code for the physics depends on the batch's shape (even trainer.train at 8 and at
    16 envs differs in the last bits), and the contact solver grows those bits. A wrong key
    or a mixed-up member would differ at O(1); so would a learning rate shared by the
    members (each adapts to its own KL) or a normaliser pooled over them (each sees its own
    envs): the other seed's run, at the same distance, is the yardstick."""
    table, layout = tiny["table"], tiny["layout"]
    cell = table.cell("a")
    alone = {}
    for seed in table.seeds:
        cfg = cells.cell_config(table, cell, seed)
        alone[seed] = trainer.train(cfg, tmp_path / str(seed), log_fn=None)
    for seed in table.seeds:
        run = layout.run_dir("a", seed)
        log = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        ref = alone[seed].history
        assert [r["iteration"] for r in log] == [r["iteration"] for r in ref] == [1, 2, 3, 4]
        other_log = alone[1 - seed].history
        for mine, own in zip(log, ref, strict=True):  # every iteration
            it = mine["iteration"]
            assert mine["train/learning_rate"] == pytest.approx(
                own["train/learning_rate"], rel=1e-6
            ), it
            # float rounding grows through the contacts: 0.2 % by iteration 2 on one AMD EPYC,
            # 1.1 % by 2 and 2.3 % by 4 on one with AVX-512 (the other seed: 10 % to 350 %)
            assert mine["loss/kl"] == pytest.approx(own["loss/kl"], rel=5e-2), it
        # the yardstick: the other seed's learning rate and KL part from this one's
        pairs = list(zip(log, other_log, strict=True))
        assert any(m["train/learning_rate"] != o["train/learning_rate"] for m, o in pairs)
        assert any(abs(m["loss/kl"] / o["loss/kl"] - 1) > 0.1 for m, o in pairs)
        # one rollout: float drift only (rel 1.2e-4 measured on loss/total on an AMD EPYC,
        # where the population's program rounds the physics of its [2, 8] batch otherwise)
        for key in ("loss/total", "loss/value", "train/reward", "train/in_view"):
            assert log[0][key] == pytest.approx(ref[0][key], rel=1e-3), key
        state = checkpoint.load_checkpoint(run).training_state  # a flax state dict
        own, other = (
            flax.serialization.to_state_dict(alone[s].training_state) for s in (seed, 1 - seed)
        )
        for part in ("params", "opt_state", "obs_stats", "lr"):
            to_own, to_other = (_distance(state[part], ref[part]) for ref in (own, other))
            assert to_other > 0, part  # the two seeds' runs differ here
            # a mixed-up member or a pooled normaliser is at O(1) of to_other; the rounding's
            # drift reached 0.035 of it (opt_state, seed 1, on an AMD EPYC with AVX-512)
            assert to_own < 0.1 * to_other, (part, to_own, to_other)


@pytest.mark.slow
def test_resume_skips_finished_and_continues_cut_run_exactly(tiny, tmp_path):
    table, whole = tiny["table"], tiny["layout"]
    cut = run_states.Layout.under(tmp_path / "cut")
    for seed in table.seeds:  # cell a was finished by an earlier call
        shutil.copytree(whole.run_dir("a", seed), cut.run_dir("a", seed))
        shutil.copytree(whole.ship_dir("a", seed), cut.ship_dir("a", seed))
    shipped_a = {s: (cut.ship_dir("a", s) / "eval.json").stat().st_mtime_ns for s in table.seeds}
    # a GPU call cut short: a is done and skipped, b's population stops after 1 iteration
    logs: list[str] = []
    states = runner.run_table(table, cut, population_size=2, max_iterations=1, log_fn=logs.append)
    assert [s.label for s in states] == ["done", "done", "training 1/4", "training 1/4"]
    assert not any("== a " in line for line in logs)
    assert {s: (cut.ship_dir("a", s) / "eval.json").stat().st_mtime_ns for s in table.seeds} == (
        shipped_a
    )
    # the next call runs on a fresh machine: only the pack carries over
    parts = packing.pack(table, cut, tmp_path / "out", log_fn=None)
    fresh = run_states.Layout.under(tmp_path / "fresh")
    packing.unpack(parts, fresh, log_fn=None)
    assert "training 1/4" in run_states.status_text(table, fresh)
    runner.run_table(table, fresh, population_size=2, log_fn=None)
    for seed in table.seeds:  # b's second call went on from its env state, and says so
        calls = (fresh.run_dir("b", seed) / run_states.CALLS).read_text().splitlines()
        assert [json.loads(c).get("resumed_envs") for c in calls] == [None, "restored"]
    for seed in table.seeds:  # b: the whole training state, its evaluation and its log
        got = checkpoint.load_checkpoint(fresh.run_dir("b", seed)).training_state
        want = checkpoint.load_checkpoint(whole.run_dir("b", seed)).training_state
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        got = json.loads((fresh.ship_dir("b", seed) / "eval.json").read_text())
        want = json.loads((whole.ship_dir("b", seed) / "eval.json").read_text())
        assert {m: got[m] for m in cells.METRICS} == {m: want[m] for m in cells.METRICS}
        log, ref = (
            [
                json.loads(x)["loss/total"]
                for x in (d.run_dir("b", seed) / "metrics.jsonl").read_text().splitlines()
            ]
            for d in (fresh, whole)
        )
        assert log == ref
    # a run folder that another budget made is refused, not silently retrained
    bigger = cells.load_table(tiny["root"] / "cells.toml", total_steps=256)
    with pytest.raises(cells.ExperimentError, match="another config"):
        run_states.run_state(bigger, fresh, bigger.cell("a"), 0)


@pytest.mark.slow
def test_a_population_resumed_at_the_phase_switch(tiny, tmp_path):
    """A call that stops exactly at the end of phase 1 (a GPU call's budget can end there);
    the next call switches to phase 2 before it has timed any iteration, and ends where
    one uninterrupted call ended, bit for bit (phase 2 starts from fresh envs either way, so
    a member whose env state is missing ends there too, its resume recorded as restarted)."""
    table, whole = tiny["table"], tiny["layout"]
    cfgs = [cells.cell_config(table, table.cell("a"), s) for s in table.seeds]
    dirs = [tmp_path / str(s) for s in table.seeds]
    population.train_population(cfgs, dirs, max_iterations=2, log_fn=None)
    assert {checkpoint.load_checkpoint(d).counters["phase"] for d in dirs} == {1}
    (dirs[0] / checkpoint.ENV_STATE).unlink()  # one member's envs restart (as from a thin pack)
    (dirs[0] / checkpoint.ENV_STATE_PREV).unlink(missing_ok=True)
    lines: list[str] = []
    results = population.train_population(
        cfgs, dirs, resume=True, max_minutes=8, log_fn=lines.append
    )
    assert [r.resumed_envs for r in results] == ["restarted", "restored"]
    assert sum("envs restart (this resume is not exact)" in line for line in lines) == 1
    assert any(line.startswith("phase 2 (moving ball) from env step 64") for line in lines)
    for seed, d in zip(table.seeds, dirs, strict=True):
        got = checkpoint.load_checkpoint(d).training_state
        want = checkpoint.load_checkpoint(whole.run_dir("a", seed)).training_state
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_population_refuses_what_it_cannot_run():
    cfg = test_train_teacher.tiny_config()
    with pytest.raises(teacher.ConfigError, match="distinct"):
        population_configs.check_population([cfg, cfg])
    other = teacher.apply_overrides(cfg, ["train.seed=1", "ppo.learning_rate=1e-2"])
    with pytest.raises(teacher.ConfigError, match="only in train.seed"):
        population_configs.check_population([cfg, other])
    evals = [
        teacher.apply_overrides(cfg, [f"train.seed={s}", "train.eval_every=5"]) for s in (0, 1)
    ]
    with pytest.raises(teacher.ConfigError, match="eval_every"):
        population_configs.check_population(evals)


def _copy_layout(tiny, root: Path) -> run_states.Layout:
    """A copy of the tiny table's runs and shipped runs under `root`."""
    layout = run_states.Layout.under(root)
    shutil.copytree(tiny["layout"].runs, layout.runs)
    shutil.copytree(tiny["layout"].data, layout.data)
    return layout


@pytest.mark.slow
def test_an_undefined_xy_distance_refuses_the_verdict(tiny, tmp_path):
    """A run none of whose episodes lasted 5 s has xy_distance None (pentapede.evaluation):
    the cell's row says so instead of a mean over the others, and the hypothesis on it is
    refused, by name, while the rest of the family is still decided."""
    table = tiny["table"]
    layout = _copy_layout(tiny, tmp_path)
    path = layout.ship_dir("a", 1) / "eval.json"
    metrics = json.loads(path.read_text())
    assert metrics["xy_distance"] is not None and metrics["settled_share"] == 1.0  # it stood
    path.write_text(json.dumps({**metrics, "xy_distance": None, "settled_share": 0.0}))
    report.write_report(table, layout)
    doc = json.loads((layout.docs / "experiments.json").read_text())
    a = doc["cells"][0]["summary"]
    seed0 = json.loads((layout.ship_dir("a", 0) / "eval.json").read_text())
    assert a["xy_distance"] == {"undefined": 1, "n": 2, "values": [seed0["xy_distance"], None]}
    assert a["settled_share"]["values"] == [1.0, 0.0]
    hyps = {h["name"]: h for h in doc["hypotheses"]}
    h = hyps["a-closer"]
    assert h["verdict"] == "refused" and h["p"] is None and h["p_holm"] is None
    assert h["refused"] == "xy_distance is undefined (no episode lasted 5 s) for a seed 1"
    assert hyps["a-equals-b"]["p"] is not None  # the others are still tested
    md = (layout.docs / "EXPERIMENTS.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| 1 | `a`"))
    assert "| undefined in 1/2 | 0.50 ± " in row  # xy_distance, then settled_share
    assert "**refused**: xy_distance is undefined (no episode lasted 5 s) for a seed 1 |" in md


def run_main(cli, argv: list[str]) -> int:
    """The script's main(argv) in this process: its exit status (a refusal in its argument
    parser exits)."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def one_line_err(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


@pytest.mark.slow
def test_the_script_refuses_bad_files_in_one_line(tiny, tmp_path, capsys):
    """Corrupt run files under --status, bad packs for --unpack and wrongly typed cells
    values: one line each, no traceback; a bad pack replaces nothing."""
    cli = experiments_cli()
    cells_file = tiny["root"] / "cells.toml"
    layout = _copy_layout(tiny, tmp_path / "root")
    argv = ["--cells", str(cells_file), "--root", str(tmp_path / "root")]
    assert cli.parse(argv).pack_mb == 55  # a pack plus the repo fit a device call's 64 MiB
    parts = packing.pack(tiny["table"], layout, tmp_path / "pack", log_fn=None)
    shutil.rmtree(layout.ship_dir("a", 0))  # a/0 and a/1 now read as trained, from runs/
    shutil.rmtree(layout.ship_dir("a", 1))
    run = layout.run_dir("a", 0)
    good = (run / "checkpoint.msgpack").read_bytes()
    (run / "checkpoint.msgpack").write_bytes(good[: len(good) // 2])
    assert run_main(cli, argv + ["--status"]) == 1
    line = one_line_err(capsys)
    assert f"corrupt checkpoint {run / 'checkpoint.msgpack'}" in line, line
    assert f"move {run} away" in line
    (run / "checkpoint.msgpack").write_bytes(good)
    config = (run / "config.json").read_text()
    (run / "config.json").write_text("{")
    assert run_main(cli, argv + ["--status"]) == 1
    assert f"{run / 'config.json'} is unreadable" in one_line_err(capsys)
    (run / "config.json").write_text(config)
    (layout.run_dir("a", 1) / run_states.DIVERGED).write_text("[not json")
    assert run_main(cli, argv + ["--status"]) == 1
    line = one_line_err(capsys)
    assert "diverged.json is unreadable" in line and "delete it to train the run on" in line
    (layout.run_dir("a", 1) / run_states.DIVERGED).unlink()
    assert run_main(cli, argv + ["--status"]) == 0
    assert "trained, not yet evaluated 2" in capsys.readouterr().out
    # packs: a cut one (exit 1), garbage or a part missing (refused as arguments, exit 2)
    before = sorted(p.relative_to(tmp_path) for p in (tmp_path / "root").rglob("*"))
    (part,) = parts
    cut = tmp_path / "cut" / part.name
    cut.parent.mkdir()
    cut.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    assert run_main(cli, argv + ["--unpack", str(cut)]) == 1
    assert "a cut or corrupt pack" in one_line_err(capsys)
    cut.write_bytes(b"PK\x03\x04 not a pack")
    assert run_main(cli, argv + ["--unpack", str(cut)]) == 2
    assert "is not a pack: it is not gzip data" in one_line_err(capsys)
    (tmp_path / "cut" / "experiments.tgz.02").write_bytes(part.read_bytes())
    assert (
        run_main(cli, argv + ["--unpack", str(part), str(tmp_path / "cut/experiments.tgz.02")]) == 2
    )
    assert "experiments.tgz.01 is missing" in one_line_err(capsys)
    assert sorted(p.relative_to(tmp_path) for p in (tmp_path / "root").rglob("*")) == before
    # a wrongly typed value in the cells file: a bad config value, exit 2
    bad = tmp_path / "bad.toml"
    bad.write_text(cells_file.read_text().replace("phase1_share = 0.5", 'phase1_share = "half"', 1))
    assert run_main(cli, ["--cells", str(bad), "--status"]) == 2
    assert "cell a: phase1_share must be a number, got 'half'" in one_line_err(capsys)


@pytest.mark.slow
def test_a_diverged_member_leaves_the_others_call_records(tiny, tmp_path, monkeypatch):
    """Both seeds of cell a train an iteration; in the next call, which resumes them, seed 1
    goes non-finite at iteration 2 (a fault injected into the real population's records): it
    is marked diverged, seed 0 was checkpointed there, keeps the call that trained it in
    calls.jsonl, with how its envs resumed, and trains on alone."""
    table, layout = tiny["table"], run_states.Layout.under(tmp_path)
    runner.run_table(table, layout, population_size=2, max_iterations=1, only=["a"],
                          log_fn=None)  # fmt: skip
    real = population._Population._records

    def records(self, metrics, dt):
        out, bad = real(self, metrics, dt)
        if self.counters["iteration"] == 2:
            bad[1] = "seed 1: non-finite train/reward at iteration 2 (injected)"
        return out, bad

    monkeypatch.setattr(population._Population, "_records", records)
    runner.run_table(table, layout, population_size=2, max_iterations=1, only=["a"],
                          log_fn=None)  # fmt: skip
    states = {s.seed: s for s in run_states.table_states(table, layout) if s.cell == "a"}
    assert states[1].state == "diverged" and "(injected)" in states[1].note
    assert states[0].label == "training 3/4"  # 2 in the population, 1 alone after it
    calls = [
        json.loads(x) for x in (layout.run_dir("a", 0) / "calls.jsonl").read_text().splitlines()
    ]
    assert [
        (c["population"], c["from_iteration"], c["to_iteration"], c.get("resumed_envs"))
        for c in calls
    ] == [(2, 0, 1, None), (2, 1, 2, "restored"), (1, 2, 3, "restored")]
    seed1 = (layout.run_dir("a", 1) / "calls.jsonl").read_text().splitlines()
    assert [json.loads(x)["to_iteration"] for x in seed1] == [1]  # not the diverged call
    assert "a/1 diverged: seed 1: non-finite" in run_states.status_text(table, layout)


def _pack_of(files: dict[str, bytes], folder: Path) -> list[Path]:
    """One pack part (experiments.tgz.00) holding ``files`` (member name -> bytes)."""
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w:") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    folder.mkdir(parents=True, exist_ok=True)
    part = folder / "experiments.tgz.00"
    part.write_bytes(gzip.compress(raw.getvalue()))
    return [part]


def test_unpack_keeps_the_old_runs_until_the_new_ones_are_whole(tmp_path, monkeypatch):
    """A pack with no run, unfinished or shipped, is refused and replaces nothing (it emptied
    every local and shipped run, exit 0); a kill mid-unpack leaves the old trees whole; a
    kill between the two renames is put back by the next unpack; a whole unpack leaves no
    staging or old tree behind."""
    layout = run_states.Layout.under(tmp_path / "root")
    old_run, old_ship = layout.run_dir("a", 0) / "x.txt", layout.ship_dir("a", 0) / "eval.json"
    for f in (old_run, old_ship):
        f.parent.mkdir(parents=True)
        f.write_text("old")
    with pytest.raises(cells.ExperimentError, match="holds no run"):
        packing.unpack(_pack_of({"docs/E.md": b"d"}, tmp_path / "p0"), layout, None)
    assert old_run.read_text() == old_ship.read_text() == "old"
    new = {"runs/b/0/y.txt": b"new", "data/b/0/eval.json": b"new", "docs/E.md": b"d"}
    parts = _pack_of(new, tmp_path / "p1")
    real = packing.atomic_files.atomic_write
    written = []

    def killed(path, data):
        written.append(path)
        if len(written) == 2:
            raise KeyboardInterrupt  # a kill after the first file
        real(path, data)

    monkeypatch.setattr(packing.atomic_files, "atomic_write", killed)
    with pytest.raises(KeyboardInterrupt):
        packing.unpack(parts, layout, log_fn=None)
    monkeypatch.undo()
    assert old_run.read_text() == old_ship.read_text() == "old"
    layout.runs.rename(layout.runs.with_name("experiments.replaced"))  # cut between renames
    packing.unpack(parts, layout, log_fn=None)
    assert (layout.run_dir("b", 0) / "y.txt").read_bytes() == b"new"
    assert (layout.ship_dir("b", 0) / "eval.json").read_bytes() == b"new"
    assert not old_run.exists() and not old_ship.exists()
    left = sorted(p.name for p in layout.runs.parent.iterdir())
    assert left == ["experiments"], left
    # between two cells every started run is shipped: such a pack is whole, its runs none
    packing.unpack(_pack_of({"data/b/0/eval.json": b"shipped"}, tmp_path / "p2"), layout, None)
    assert (layout.ship_dir("b", 0) / "eval.json").read_bytes() == b"shipped"
    assert layout.runs.is_dir() and not any(layout.runs.iterdir())
