"""Screening recipe variants (experiments/screening.py, scripts/screen_recipes.py): the shipped
screen file, its refusals, the ranking rule, and a tiny screen end to end on the CPU, whose
variants each compute what they compute trained alone."""

import dataclasses
import json
from pathlib import Path

import flax
import pytest
from test_experiments import _distance

import pentapede
from experiments import screening
from pentapede import evaluation
from pentapede.config import PENALTY_SCALES
from teacher import checkpoint, policy, population_configs, presets, trainer
from teacher.config import phase_env_overrides
from teacher.overrides import apply_overrides

ROOT = Path(__file__).resolve().parents[1]
SCREEN = ROOT / "experiments" / "teacher_v3_screen.toml"

TINY_SCREEN = """
[screen]
preset = "teacher"
total_steps = 128
full_steps = 256
seed = 0
eval_seed = 2000
eval_episodes = 4
overrides = ["train.num_envs=8", "train.horizon=4", "ppo.minibatch_size=16",
  "ppo.num_epochs=2", "network.actor_hidden=16,16", "network.critic_hidden=16,16",
  "env.episode_seconds=1", "train.phase1_steps=64", "train.penalty_ramp_steps=64",
  "train.checkpoint_every=100", "train.eval_every=0"]

[rule]
fall_rate = { at_most = 0.02 }
tree_collision_rate = { at_most = 0.10 }
xy_step = 0.05

[[variant]]
name = "v3"
why = "the preset"
overrides = []

[[variant]]
name = "no-approach"
why = "without the approach term, a wider first action noise"
overrides = ["env.approach_scale=0", "network.init_log_std=-1.0"]
"""


def write_screen(path: Path, text: str = TINY_SCREEN) -> Path:
    path.write_text(text)
    return path


def test_the_shipped_screen_is_one_population_of_v3_variants():
    screen = screening.load_screen(SCREEN)
    assert screen.preset == "teacher" and screen.eval_seed == 2000 != 1000
    assert [v.name for v in screen.variants][0] == "v3" and not screen.variants[0].overrides
    for v in screen.variants:  # every change names the diagnosis row it answers
        assert "'timeout, far'" in v.why or "'tree'" in v.why, v.name
    cfgs = screening.configs(screen)
    assert {c.train.total_steps for c in cfgs} == {screen.total_steps}
    assert cfgs[0] == apply_overrides(
        presets.make_config("teacher"),
        [*screen.overrides, f"train.total_steps={screen.total_steps}", "train.seed=0"],
    )
    # one program: every term of any variant, at its largest; each variant's own scales
    shared = population_configs.shared_config(cfgs)
    assert shared.env["approach_scale"] == max(c.env["approach_scale"] for c in cfgs)
    scales = population_configs.member_scales(cfgs, 2)
    for k, c in enumerate(cfgs):
        assert float(scales["approach"][k]) == pytest.approx(c.env["approach_scale"])
        assert float(scales["tree_proximity"][k]) == pytest.approx(c.env["tree_proximity_scale"])
    # phase 1 keeps the approach term and drops every penalty (teacher v3's schedule)
    phase1 = population_configs.member_scales(cfgs, 1)
    assert "approach" in phase1 and not set(phase1) & {n.removesuffix("_scale") for n in
                                                        PENALTY_SCALES}  # fmt: skip


@pytest.mark.parametrize(
    "change, message",
    [
        (("fall_rate = { at_most = 0.02 }", "falls = { at_most = 0.02 }"), "'falls' is not one"),
        (('name = "no-approach"', 'name = "v3"'), "names must be distinct"),
        (
            ('overrides = ["env.approach_scale=0", ', 'overrides = ["ppo.learning_rate=1e-2", '),
            "cannot train together",
        ),
        (('"network.init_log_std=-1.0"', '"env.approach_scale=-1"'), "variant no-approach"),
        (("full_steps = 256", "full_steps = 64"), "full_steps must be >= total_steps"),
    ],
)
def test_a_bad_screen_file_is_refused_in_one_line(tmp_path, change, message):
    bad = TINY_SCREEN.replace(*change)
    assert bad != TINY_SCREEN
    with pytest.raises(screening.ScreenError, match=message) as info:
        screening.load_screen(write_screen(tmp_path / "bad.toml", bad))
    assert "\n" not in str(info.value)


def test_the_rule_ranks_gates_then_distance_then_in_view(tmp_path):
    screen = screening.load_screen(write_screen(tmp_path / "s.toml"))
    screen = dataclasses.replace(
        screen,
        variants=tuple(screening.Variant(n, "", ()) for n in ("far", "near", "safe", "falls")),
    )
    base = {k: 0.0 for k in screening.RANKED} | {"joint_speed_within_limit": 1.0}

    def figures(**kw):
        return {**base, **kw}

    results = {
        "far": figures(xy_distance=0.90, in_view=0.99),
        "near": figures(xy_distance=0.41, in_view=0.90),  # same 0.05 m step as "safe"
        "safe": figures(xy_distance=0.42, in_view=0.95),
        "falls": figures(xy_distance=0.10, in_view=0.99, fall_rate=0.05),  # fails a gate
    }
    rows = screening.rank(screen, results)
    assert [r["variant"] for r in rows] == ["safe", "near", "far", "falls"]
    assert rows[-1]["fails"] == ["fall_rate <= 0.02"] and rows[0]["rank"] == 1
    results["safe"]["xy_distance"] = None  # no episode lasted 5 s: never ahead on distance
    assert [r["variant"] for r in screening.rank(screen, results)][:2] == ["near", "far"]


@pytest.fixture(scope="module")
def tiny_screen(tmp_path_factory):
    root = tmp_path_factory.mktemp("screen")
    screen = screening.load_screen(write_screen(root / "tiny.toml"))
    logs: list[str] = []
    rows = screening.run(screen, root / "out", log_fn=logs.append)
    return {"root": root, "screen": screen, "out": root / "out", "rows": rows, "logs": logs}


@pytest.mark.slow
def test_a_tiny_screen_ranks_its_variants_and_each_computes_what_it_computes_alone(
    tiny_screen, tmp_path
):
    """Each variant of the population against its config trained alone by trainer.train:
    the same numbers up to float rounding (XLA's CPU code depends on the batch's shape, see
    test_experiments' population test), where the other variant, which differs in its
    reward scales and first action noise, is the yardstick. Its reward scales reach its
    rewards: the variant without the approach term logs none."""
    screen, out = tiny_screen["screen"], tiny_screen["out"]
    assert any(line.startswith("K=2 it") for line in tiny_screen["logs"])
    ranking = json.loads((out / "ranking.json").read_text())
    assert ranking["winner"] == tiny_screen["rows"][0]["variant"]
    assert {r["variant"] for r in ranking["ranking"]} == {"v3", "no-approach"}
    assert f"cp -r {out / ranking['winner']}" in ranking["winner_command"]
    assert "train.total_steps=256" in (out / "ranking.md").read_text()

    cfgs = screening.configs(screen)
    alone = [trainer.train(c, tmp_path / v.name, log_fn=None) for c, v in
             zip(cfgs, screen.variants, strict=True)]  # fmt: skip
    logs = [
        [json.loads(x) for x in (out / v.name / checkpoint.METRICS).read_text().splitlines()]
        for v in screen.variants
    ]
    assert max(abs(r["reward/approach"]) for r in logs[0]) > 0
    assert all(r["reward/approach"] == 0 for r in logs[1])  # its scale 0 in the shared env
    for k in range(2):
        mine, own, other = logs[k], alone[k].history, alone[1 - k].history
        assert [r["iteration"] for r in mine] == [r["iteration"] for r in own] == [1, 2, 3, 4]
        for m, o in zip(mine, own, strict=True):
            assert m["train/learning_rate"] == pytest.approx(o["train/learning_rate"], rel=1e-6)
        # the KL's rounding drift against the other variant's gap, at their largest: 8.4 %
        # against 98 % measured (variant 1, iteration 4, XLA held to AVX2 on an AMD EPYC)
        drift, gap = (
            max(abs(m["loss/kl"] / o["loss/kl"] - 1) for m, o in zip(mine, ref, strict=True))
            for ref in (own, other)
        )
        assert drift < 0.25 * gap, (k, drift, gap)
        for key in ("loss/total", "train/reward", "train/in_view"):  # one rollout: drift only
            assert mine[0][key] == pytest.approx(own[0][key], rel=1e-3), key
        assert any(m["train/reward"] != o["train/reward"] for m, o in zip(mine, other, strict=True))
        state = checkpoint.load_checkpoint(out / screen.variants[k].name).training_state
        ref_own, ref_other = (
            flax.serialization.to_state_dict(alone[j].training_state) for j in (k, 1 - k)
        )
        for part in ("params", "obs_stats"):
            to_own, to_other = (
                _distance(state[part], ref_own[part]),
                _distance(state[part], ref_other[part]),
            )
            # the rounding's drift reached 0.0066 of to_other (params, variant 1, AVX2)
            assert to_own < 0.1 * to_other, (k, part, to_own, to_other)


@pytest.mark.slow
def test_a_tiny_screen_evaluates_each_variant_as_its_own_env_would(tiny_screen):
    """The screen's evaluation (one program: the shared env with each variant's reward
    scales) against evaluation.evaluate on the variant's own env: the same episodes (up to
    the rounding drift of two programs), the return of its own scales and not the other
    variant's, a provenance block of its checkpoint; and a second call reads the file back
    instead of evaluating again."""
    screen, out = tiny_screen["screen"], tiny_screen["out"]
    for v in screen.variants:
        saved = json.loads((out / v.name / "eval_2000.json").read_text())
        sha = saved["provenance"]["checkpoint_sha256"]
        assert sha == checkpoint_sha(out / v.name) and saved["episodes"] == 4
        teacher = policy.load_policy(out / v.name)
        own = {}  # the policy on its own env, and on the other variant's
        for name, w in (("own", v), ("other", screen.variants[v.name == "v3"])):
            env = pentapede.make_env(**phase_env_overrides(screening.variant_config(screen, w), 2))
            own[name] = evaluation.evaluate(env, lambda s, t=teacher: t(s.obs), 4, 2000)
        # two programs on the CPU: the episodes of these untrained policies drift apart by
        # float rounding (measured: return 0.16 %, power 1.2 % and 6 %); in view and the
        # episode length are held to 5 % of the steps, the return to a tenth of what the other
        # variant's scales move it by
        assert saved["in_view"] == pytest.approx(own["own"]["in_view"], abs=0.05), v.name
        length = own["own"]["episode_length"]
        assert saved["episode_length"] == pytest.approx(length, abs=0.05 * length), v.name
        off = abs(saved["return"] - own["own"]["return"])
        assert off < 0.1 * abs(own["other"]["return"] - own["own"]["return"]), v.name
    stamps = [(out / v.name / "eval_2000.json").stat().st_mtime_ns for v in screen.variants]
    screening.run(screen, out, log_fn=None)
    assert stamps == [(out / v.name / "eval_2000.json").stat().st_mtime_ns for v in
                      screen.variants]  # fmt: skip


def checkpoint_sha(run: Path) -> str:
    from pentapede import provenance

    return provenance.sha256_file(run / checkpoint.CHECKPOINT)


@pytest.mark.slow
def test_a_run_folder_of_another_recipe_is_refused(tiny_screen, tmp_path):
    screen = tiny_screen["screen"]
    changed = TINY_SCREEN.replace('why = "the preset"\noverrides = []', 'why = "the preset"\n'
                                  'overrides = ["env.approach_scale=0.3"]')  # fmt: skip
    other = screening.load_screen(write_screen(tmp_path / "other.toml", changed))
    assert other.variants[0].overrides != screen.variants[0].overrides
    with pytest.raises(screening.ScreenError, match="another config"):
        screening.trained(other, tiny_screen["out"])
