"""Regularized Online Adaptation (teacher/roa.py): the two losses' stop-gradients, an adapted
policy blind to the extrinsics, checkpoints and --resume carrying mu and phi, a CPU run in
which phi learns z, the ONNX export of the adapted policy, the sweep script on it, and a
student that never reads the extrinsics."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import pentapede
import teacher
from pentapede import cli, provenance, robustness
from teacher import checkpoint, config, presets, roa, trainer
from teacher import export as teacher_export
from teacher.losses import LossSettings, ppo_loss
from teacher.networks import Critic


def roa_config(*extra: str) -> config.Config:
    """The tiny run's config (teacher.presets.SMOKE_ROA) with ``extra`` overrides."""
    return presets.make_config("smoke-roa", extra)


ITERATIONS = config.iterations(roa_config())  # the smoke-roa preset's budget: 80


# ----------------------------------------------------------------- the networks alone
PARTS = (6, 3, 8 * 5)  # state, extrinsics, an 8-step history of 5 values


def actor_and_params(latent="oracle", *extra):
    cfg = roa_config(*extra)
    actor = roa.make_actor(cfg, PARTS, action_size=4, latent=latent)
    key = jax.random.PRNGKey(0)
    obs = jax.random.normal(key, (32, sum(PARTS)))
    critic = Critic((8,))
    params = {"actor": actor.init(key, obs[:1]), "critic": critic.init(key, obs[:1])}
    return cfg, actor, critic, params, obs


def adam_count(count: int):
    return (optax.EmptyState(), optax.ScaleByAdamState(jnp.asarray(count, jnp.int32), None, None))


def nonzero(tree) -> bool:
    return any(bool(jnp.any(x != 0)) for x in jax.tree.leaves(tree))


def test_mu_gets_no_gradient_from_phis_loss_and_phi_none_from_the_regularizer():
    for extra, learns, frozen in (
        (["roa.regularizer_weight=0"], "adaptation", "encoder"),  # phi's loss alone
        (["roa.adaptation_weight=0"], "encoder", "adaptation"),  # mu's regularizer alone
    ):
        cfg, actor, _, params, obs = actor_and_params("oracle", *extra)
        loss = roa.make_loss(cfg, actor, updates_per_env_step=1.0)
        grads = jax.jit(jax.grad(lambda p, f=loss, x=obs: f(p, x, adam_count(10**6))[0]))(params)
        g = grads["actor"]["params"]
        assert nonzero(g[learns]), extra
        assert not nonzero(g[frozen]), extra
        assert not nonzero(g["policy"]) and not nonzero(grads["critic"])


def test_phi_gets_no_gradient_from_the_rl_loss():
    _, actor, critic, params, obs = actor_and_params()
    n, a = obs.shape[0], 4
    key = jax.random.PRNGKey(1)
    batch = {
        "obs": obs,
        "critic_obs": obs,
        "action": jax.random.normal(key, (n, a)),
        "logp": jnp.zeros((n, a)),
        "mean": jnp.zeros((n, a)),
        "advantages": jax.random.normal(key, (n, 1)),
        "targets": jnp.zeros((n, 1)),
        "values": jnp.zeros((n, 1)),
    }
    ones = (1.0,) * a
    settings = LossSettings(0.2, True, 1.0, 0.0, 0.001, True, False, ones, ones, (0.0,) * a)
    log_std = params["actor"]["params"]["log_std"]

    def rl(p):
        return ppo_loss(p, batch, log_std, 0.0, actor.apply, critic.apply, settings)[0]

    g = jax.jit(jax.grad(rl))(params)["actor"]["params"]
    assert nonzero(g["policy"]) and nonzero(g["encoder"])  # through z into mu
    assert not nonzero(g["adaptation"])


def test_lambda_waits_then_ramps_with_the_update_count():
    cfg = roa_config("roa.regularizer_weight=2")
    for count, want in ((0, 0.0), (100, 0.0), (150, 1.0), (200, 2.0), (500, 2.0)):
        assert float(roa.regularizer_weight(cfg, adam_count(count), 100.0, 100.0)) == want
    for count, want in ((99, 0.0), (100, 2.0)):  # no ramp: at once
        assert float(roa.regularizer_weight(cfg, adam_count(count), 100.0, 0.0)) == want


def test_every_twentieth_iteration_rolls_out_on_z_hat():
    cfg = roa_config()
    per_iteration = 6  # updates
    rolled = [bool(roa.adapted_rollout(cfg, adam_count(i * per_iteration), per_iteration))
              for i in range(60)]  # fmt: skip
    assert [i for i, r in enumerate(rolled) if r] == [19, 39, 59]
    off = roa_config("roa.adapted_rollout_every=0")
    assert not any(bool(roa.adapted_rollout(off, adam_count(i), 1)) for i in range(40))


def test_acting_on_z_hat_reads_no_extrinsics_and_keeps_rl_off_phi():
    """The training actor on an adapted iteration: the adapted policy's action, blind to the
    extrinsics; RL's gradient reaches the policy but neither phi nor mu. On the others it is
    the oracle's."""
    _, actor, _, params, obs = actor_and_params()
    adapted = roa.make_actor(roa_config(), PARTS, 4, "adapted")
    s, e, _ = PARTS
    shifted = obs.at[:, s : s + e].add(5.0)

    def act(x, flag, p=params["actor"]):
        return actor.apply(p, x, jnp.asarray(flag), method=roa.AdaptiveActor.act_on)[0]

    np.testing.assert_allclose(act(obs, True), adapted.apply(params["actor"], obs)[0], atol=1e-6)
    assert np.array_equal(act(obs, True), act(shifted, True))
    assert np.array_equal(act(obs, False), actor.apply(params["actor"], obs)[0])
    g = jax.grad(lambda p: jnp.sum(act(obs, True, p) ** 2))(params["actor"])["params"]
    assert nonzero(g["policy"]) and not nonzero(g["adaptation"]) and not nonzero(g["encoder"])


def test_the_adapted_action_does_not_change_with_the_extrinsics():
    _, adapted, _, params, obs = actor_and_params("adapted")
    oracle = roa.make_actor(roa_config(), PARTS, 4, "oracle")
    s, e, _ = PARTS
    shifted = obs.at[:, s : s + e].add(5.0)
    mean, _ = adapted.apply(params["actor"], obs)
    assert np.array_equal(mean, adapted.apply(params["actor"], shifted)[0])
    assert not np.allclose(
        oracle.apply(params["actor"], obs)[0], oracle.apply(params["actor"], shifted)[0]
    )


def test_a_config_saved_with_the_step_schedule_loads_as_it_was_meant():
    """Configs saved before the schedule became shares of the budget (teacher v3's screen,
    shipped) load: the ramp's steps as the share of their budget they were, and what that
    version did not do (a pause before the ramp, z_hat rollouts, phi's own rate) off."""
    raw = json.loads(open("data/teacher-v3-screen/no-approach/config.json").read())
    assert "regularizer_ramp_steps" in raw["roa"]
    r = checkpoint.read_config("data/teacher-v3-screen/no-approach").roa
    steps, total = raw["roa"]["regularizer_ramp_steps"], raw["train"]["total_steps"]
    assert r.regularizer_ramp == pytest.approx(min(steps / total, 1.0))
    assert (r.regularizer_start, r.adapted_rollout_every, r.adaptation_learning_rate) == (0, 0, 0)


def test_roa_needs_its_observations_and_history():
    with pytest.raises(config.ConfigError, match="train.obs_key=privileged: must be"):
        roa_config("train.obs_key=privileged")
    with pytest.raises(config.ConfigError, match="proprio_history_length > 0"):
        roa_config("env.proprio_history_length=0")
    with pytest.raises(config.ConfigError, match="at least one step"):
        roa_config("roa.adaptation_kernel=6")


def test_teacher_roa_is_the_teacher_plus_randomization_and_roa():
    v2, roa_cfg = presets.make_config("teacher"), presets.make_config("teacher-roa")
    assert roa_cfg.roa.enabled and not v2.roa.enabled
    assert {k: v for k, v in roa_cfg.env.items() if k in v2.env} == v2.env  # v2's recipe
    assert roa_cfg.env["randomize_dynamics"] and roa_cfg.ppo == v2.ppo
    assert roa_cfg.train.total_steps == v2.train.total_steps
    # DWBC's schedule in shares of whatever budget the run has
    assert (roa_cfg.roa.regularizer_start, roa_cfg.roa.regularizer_ramp) == (0.3, 0.4)
    assert roa_cfg.roa.regularizer_weight == 0.1 and roa_cfg.roa.adapted_rollout_every == 20
    assert roa_cfg.train.obs_key == "privileged_without_linvel+extrinsics+proprio_history"
    # pentapede.robustness marks cells against these ranges
    from pentapede import robustness

    ranges = {"friction": "ground_friction", "base_payload": "base_payload",
              "hand_payload": "hand_payload", "push": "push_speed"}  # fmt: skip
    for factor in robustness.FACTORS:
        if factor.name in ranges:
            assert tuple(roa_cfg.env[ranges[factor.name]]) == factor.trained, factor.name
    lo = max(roa_cfg.env["kp_scale"][0], roa_cfg.env["torque_scale"][0])
    hi = min(roa_cfg.env["kp_scale"][1], roa_cfg.env["torque_scale"][1])
    assert robustness.factors(["motor_strength"])[0].trained == (lo, hi)
    assert robustness.factors(["delay"])[0].trained == tuple(
        1000 * t for t in roa_cfg.env["action_delay"]
    )


# ------------------------------------------------------------- tiny training runs
_RUNS: dict = {}
SPLIT = 3  # the resume check's iterations: 1, then 2 resumed, against 3 in one call


@pytest.fixture(scope="module")
def roa_runs(tmp_path_factory):
    """A: 1 iteration, then --resume for SPLIT - 1 more; B: SPLIT iterations in one call (the
    same state as A's), then resumed to all ITERATIONS (the runs the later tests read)."""
    if not _RUNS:
        cfg = roa_config()
        a, b = tmp_path_factory.mktemp("roa_a"), tmp_path_factory.mktemp("roa_b")
        trainer.train(cfg, a, max_iterations=1, log_fn=None)
        resumed = trainer.train(cfg, a, resume=True, max_iterations=SPLIT - 1, log_fn=None)
        split = trainer.train(cfg, b, max_iterations=SPLIT, log_fn=None)
        whole = trainer.train(cfg, b, resume=True, log_fn=None)
        _RUNS.update(cfg=cfg, a=a, b=b, resumed=resumed, split=split, whole=whole)
    return _RUNS


@pytest.mark.slow
def test_checkpoints_and_resume_carry_mu_and_phi(roa_runs):
    resumed, split = roa_runs["resumed"], roa_runs["split"]
    assert resumed.counters["iteration"] == split.counters["iteration"] == SPLIT
    assert roa_runs["whole"].counters["iteration"] == ITERATIONS
    params = checkpoint.load_checkpoint(roa_runs["a"]).training_state["params"]["actor"]
    assert {"encoder", "adaptation", "policy", "log_std"} <= set(params["params"])
    for x, y in zip(
        jax.tree.leaves(resumed.training_state), jax.tree.leaves(split.training_state), strict=True
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    ours = jax.tree.leaves(split.training_state.params["actor"]["params"]["adaptation"])
    saved = jax.tree.leaves(params["params"]["adaptation"])
    for x, y in zip(ours, saved, strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-6, atol=1e-7)


def _latent_records(roa_runs):
    records = [json.loads(x) for x in (roa_runs["b"] / "metrics.jsonl").read_text().splitlines()]
    error = np.array([r["loss/latent_error"] for r in records])
    spread = np.array([r["loss/latent_spread"] for r in records])
    return records, error, spread


@pytest.mark.slow
def test_phi_reads_z_before_the_pull_and_the_schedule_runs(roa_runs):
    """Before lambda's pull (its first 30 %) phi learns: its error |z - z_hat| falls from
    its start to about z's spread about its mean. Whether it goes below that spread (phi
    reading the dynamics beyond z's average) is not asserted: in this tiny run the two are
    within the CPU's rounding, error / spread 0.98 on one AMD EPYC and 1.06 on one with
    AVX-512 (docs/BENCHMARKS.md, "ROA on the CPU"); a phi that does not learn stays at its
    start, 1.6 times the spread. The schedule and the z_hat rollouts ran as configured, and
    the in-training evaluation reports the adapted policy beside the oracle."""
    cfg = roa_runs["cfg"]
    records, error, spread = _latent_records(roa_runs)
    before = slice(int(0.25 * ITERATIONS), int(0.3 * ITERATIONS))  # lambda still 0
    print(f"latent error {error[0]:.3f} -> {error[before].mean():.3f} (spread "
          f"{spread[before].mean():.3f}) -> {error[-10:].mean():.3f} (spread "
          f"{spread[-10:].mean():.3f})")  # fmt: skip
    assert error[before].mean() < 0.75 * error[0], (error, spread)
    assert error[-10:].mean() < 0.5 * error[0], error
    lam = [r["train/roa_lambda"] for r in records]
    assert max(lam[before]) == 0.0 and lam[-1] == pytest.approx(cfg.roa.regularizer_weight)
    adapted = [i for i, r in enumerate(records) if r["train/adapted_rollout"] == 1.0]
    assert adapted == [19, 39, 59, 79]
    evaluated = [r for r in records if "eval/return" in r]
    assert evaluated and all("eval_adapted/return" in r for r in evaluated)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue 27's goal, not met on the CPU: once lambda pulls, z's spread falls to what "
    "phi reads of 8 steps of standing, and phi's error stays 1.3x it (docs/BENCHMARKS.md, "
    "'ROA on the CPU'); strict, so that it is seen the day it holds",
)
def test_phi_beats_z_mean_at_the_end_of_the_cpu_run(roa_runs):
    _, error, spread = _latent_records(roa_runs)
    assert error[-10:].mean() < spread[-10:].mean(), (error, spread)


@pytest.mark.slow
def test_the_loaded_adapted_teacher_ignores_the_extrinsics(roa_runs):
    oracle = teacher.load_policy(roa_runs["b"], latent="oracle")
    adapted = teacher.load_policy(roa_runs["b"], latent="adapted")
    env = adapted.make_env()
    adapted.check_env(env)
    sizes = env.observation_sizes
    key = jax.random.PRNGKey(4)
    obs = {k: jax.random.normal(jax.random.fold_in(key, i), (3, sizes[k]))
           for i, k in enumerate(roa_runs["cfg"].train.obs_key.split("+"))}  # fmt: skip
    other = {**obs, "extrinsics": obs["extrinsics"] + 2.0}
    assert np.array_equal(adapted(obs), adapted(other))
    assert not np.array_equal(oracle(obs), oracle(other))
    with pytest.raises(ValueError, match="without ROA"):
        teacher.load_policy("data/teacher", latent="adapted")


@pytest.mark.slow
def test_the_adapted_policy_exports_to_onnx(roa_runs, tmp_path):
    adapted = teacher.load_policy(roa_runs["b"], latent="adapted")
    path = teacher_export.export_onnx(adapted, tmp_path / "teacher.onnx")
    assert teacher_export.input_names(adapted) == {
        "privileged_without_linvel": 97,
        "proprio_history": 8 * 60,
    }
    assert teacher_export.parity(adapted, path, batch=6) < 1e-4
    with pytest.raises(ValueError, match="latent='adapted'"):
        teacher_export.build_model(teacher.load_policy(roa_runs["b"], latent="oracle"))


@pytest.mark.slow
def test_the_sweep_script_on_both_latents(roa_runs, tmp_path):
    """scripts/robustness.py: a line per latent, the cells' JSON, table and plot, into a
    folder that did not exist (it was a traceback at the first save: issue 29); run again it
    has nothing left to do."""
    from test_faults import run_main

    folder = tmp_path / "new" / "folder"
    out = str(folder / "sweep")
    argv = [str(roa_runs["b"]), "--out", out, "--episodes", "2", "--factors", "delay",
            "--latent", "oracle", "adapted", "--env", "episode_seconds=0.1"]  # fmt: skip
    assert run_main("robustness", argv) == 0
    result = json.loads((folder / "sweep.json").read_text())
    labels = [f"{roa_runs['b']} (oracle)", f"{roa_runs['b']} (adapted)"]
    assert list(result["policies"]) == labels
    keys = ["nominal", "delay=5", "delay=10", "delay=15", "delay=20"]
    sha = provenance.sha256_file(roa_runs["b"] / "checkpoint.msgpack")
    for label in labels:
        assert list(result["policies"][label]["cells"]) == keys
        block = result["policies"][label]["provenance"]  # what each line was measured on
        assert block["checkpoint_sha256"] == sha and block["renderer"] is None
        assert block["commit"] == provenance.commit() and len(block["model_hash"]) == 64
    table = (folder / "sweep.md").read_text()
    assert "| delay | 20 | yes |" in table
    for metric in ("return", "fall rate", "in view", "tree collision rate", "arm hit rate"):
        assert f"### {metric}" in table, metric  # each with its 95 % interval
    cell = result["policies"][labels[0]]["cells"]["nominal"]
    lo, hi = robustness.interval(cell, "fall_rate", 2)
    assert 0.0 <= lo <= cell["fall_rate"] <= hi <= 1.0 and hi - lo > 0.3  # 2 episodes: wide
    assert f"[{lo:.2f}, {hi:.2f}]" in table
    assert (folder / "sweep.png").stat().st_size > 10_000
    assert run_main("robustness", argv) == 0  # resumes: every cell is done
    assert json.loads((folder / "sweep.json").read_text())["policies"] == result["policies"]
    # cells saved for another checkpoint (a retrained policy) are run again, not reused
    stale = json.loads((folder / "sweep.json").read_text())
    stale["policies"][labels[0]]["provenance"]["checkpoint_sha256"] = "0" * 64
    stale["policies"][labels[0]]["cells"]["delay=5"]["return"] = -1e9
    (folder / "sweep.json").write_text(json.dumps(stale))
    assert run_main("robustness", argv) == 0
    again = json.loads((folder / "sweep.json").read_text())["policies"][labels[0]]
    assert again["provenance"]["checkpoint_sha256"] == sha
    assert (
        again["cells"]["delay=5"]["return"]
        == result["policies"][labels[0]]["cells"]["delay=5"]["return"]
    )
    # a policy whose return counts another reward (the shipped teacher: no penalties, eq. 2
    # alone) is refused beside these lines, before anything runs
    other = [*argv[:1], "data/teacher", *argv[1:]]
    assert run_main("robustness", other) == cli.BAD_INPUT
    assert json.loads((folder / "sweep.json").read_text())["policies"].keys() == set(labels)


def test_reward_recipes_of_the_sweep():
    from pentapede import robustness

    cfg = pentapede.make_env().config
    same = robustness.reward_recipe(cfg)
    assert same == robustness.reward_recipe(dataclasses.replace(cfg, ball_speed=0.1))
    assert same != robustness.reward_recipe(dataclasses.replace(cfg, reward="eq3"))
    assert same != robustness.reward_recipe(dataclasses.replace(cfg, power_scale=1e-4))


def test_the_sweeps_intervals_on_known_numbers():
    """Wilson's interval of 1 fall in 4 episodes, worked out (z = 1.96, z^2 = 3.8415): centre
    (p + z^2 / 2n) / (1 + z^2 / n) = 0.7302 / 1.9604 = 0.3725, half width z / 1.9604 x
    sqrt(p (1 - p) / n + z^2 / 4n^2) = 0.9998 x sqrt(0.0469 + 0.0600) = 0.3269: [0.046,
    0.699]; a return's normal interval, mean +- z std / sqrt(n); an in-view mean near 1
    whose normal interval would pass 1 is cut there (a share of steps is at most 1)."""
    from pentapede import robustness

    lo, hi = robustness.interval({"fall_rate": 0.25}, "fall_rate", 4)
    assert (lo, hi) == pytest.approx((0.0456, 0.6994), abs=1e-4)
    lo, hi = robustness.interval({"return": 100.0, "return_std": 20.0}, "return", 16)
    assert (lo, hi) == pytest.approx((100 - 1.959964 * 5, 100 + 1.959964 * 5))
    lo, hi = robustness.interval({"in_view": 0.95, "in_view_std": 0.2}, "in_view", 16)
    assert lo == pytest.approx(0.95 - 1.959964 * 0.05) and hi == 1.0


def test_sweeps_of_different_rewards_compare_side_by_side(tmp_path):
    """scripts/compare_sweeps.py on the committed sweeps (docs/robustness/: the old teacher's
    and teacher-roa's, whose rewards differ): a column per line, the worst and the mean over
    the cells inside the ranges as worked out from the JSONs; sweeps of other episodes or an
    unfinished one are refused in one line."""
    from test_faults import run_main

    from pentapede import robustness

    def pct(share: float, digits: int) -> str:  # as the table writes a share: "47 %"
        return f"{share:.{digits}%}".replace("%", " %")

    docs = Path(__file__).resolve().parent.parent / "docs" / "robustness"
    old, roa = (
        json.loads((docs / f"{n}.json").read_text()) for n in ("shipped_teacher", "teacher_roa")
    )
    out = tmp_path / "compare.md"
    argv = [str(docs / "shipped_teacher.json"), str(docs / "teacher_roa.json"), "--out", str(out),
            "--name", "data/teacher=old teacher"]  # fmt: skip
    assert run_main("compare_sweeps", argv) == 0
    table = out.read_text()
    assert "| old teacher | data/teacher-roa (oracle) | data/teacher-roa (adapted) |" in table
    cells = old["policies"]["data/teacher"]["cells"]
    f03 = cells["friction=0.3"]
    assert f"| friction | 0.3 | yes | {pct(f03['fall_rate'], 0)} / {f03['in_view']:.2f} |" in table
    inside = [
        robustness.cell_key(f, v) for f, v in old["cells"] if robustness.in_training_range(f, v)
    ]
    worst = max(cells[k]["fall_rate"] for k in inside)
    mean = sum(cells[k]["fall_rate"] for k in inside) / len(inside)
    row = next(line for line in table.splitlines() if "cells in range: worst" in line)
    assert f"| {pct(worst, 0)} / " in row and len(inside) == 16
    row = next(line for line in table.splitlines() if "cells in range: mean" in line)
    assert f"| {pct(mean, 1)} / " in row
    other = dict(roa, episodes=256)
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="differ in their episodes"):
        robustness.comparison([old, other])
    unfinished = json.loads(json.dumps(roa))
    del unfinished["policies"]["data/teacher-roa (oracle)"]["cells"]["push=2"]
    with pytest.raises(ValueError, match="unfinished"):
        robustness.comparison([old, unfinished])
    refused = [str(docs / "shipped_teacher.json"), str(tmp_path / "other.json")]
    assert run_main("compare_sweeps", refused) == cli.BAD_INPUT


def test_the_shipped_roa_runs_log_read_back(capsys):
    """scripts/training_log.py on data/teacher-roa (two chunks: 275 iterations, then the
    resume to 1526): each chunk's rate percentiles after its first iteration, and phi's error
    against z's spread over an iteration range, as worked out from the log itself."""
    import gzip

    from test_faults import run_main

    run = Path(__file__).resolve().parent.parent / "data" / "teacher-roa"
    with gzip.open(run / "metrics.jsonl.gz", "rt") as f:
        records = [json.loads(line) for line in f]
    assert run_main("training_log", [str(run), "--ranges", "1517-1526"]) == 0
    out = capsys.readouterr().out
    second = [r["train/env_steps_per_s"] for r in records if r["iteration"] > 276]
    assert "chunk 2: iterations 276-1526 (300,023,808 env steps), env steps/s p5 " in out
    assert f"median {np.median(second):,.0f}" in out and "chunk 3" not in out
    last = [r for r in records if r["iteration"] >= 1517]
    error = np.mean([r["loss/latent_error"] for r in last])
    spread = np.mean([r["loss/latent_spread"] for r in last])
    assert (
        f"| 1517-1526 (300 M) | 0.100 | {error:.3f} | {spread:.3f} | {error / spread:.2f} |" in out
    )


def test_the_student_never_reads_extrinsics():
    """The student acts on its images and obs["state"] alone (student/dagger/device.py's act,
    the one DAgger and evaluation run): extrinsics, privileged values and the history could
    be anything (docs/BENCHMARKS.md says why the student takes z_hat from phi instead)."""
    from student import networks
    from student.dagger import device

    net = networks.NetworkConfig(image_height=16, image_width=16, conv_channels=(4,))
    params = networks.init_params(net, jax.random.PRNGKey(0))
    act = jax.jit(device.make_student_act(net))
    images = jnp.zeros((2, 16, 16, 3), jnp.uint8)
    state = jax.random.normal(jax.random.PRNGKey(1), (2, networks.STATE_SIZE))
    clean = act(params, networks.identity_normalizer(), images, {"state": state})
    nan = jnp.full((2, 128), jnp.nan)
    poisoned = {"state": state, "extrinsics": nan, "privileged": nan, "proprio_history": nan,
                "privileged_without_linvel": nan}  # fmt: skip
    dirty = act(params, networks.identity_normalizer(), images, poisoned)
    for a, b in zip(clean, dirty, strict=True):
        assert np.isfinite(np.asarray(b)).all() and np.array_equal(a, b)
