"""Config presets, dotted overrides with type coercion, JSON round trip."""

import dataclasses
import json

import pytest

from teacher import config, presets


def test_presets_resolve_and_validate():
    for name in presets.PRESETS:
        cfg = presets.make_config(name)
        config.validate(cfg)
        assert cfg.preset == name
    paper = presets.paper_config()
    assert paper.train.num_envs == 2048 and paper.train.horizon == 24
    assert paper.ppo.minibatch_size == 8192 and paper.ppo.num_epochs == 5
    assert paper.ppo.learning_rate == 3e-4 and paper.ppo.desired_kl == 0.008
    assert paper.network.actor_hidden == (256, 128, 64) and paper.network.activation == "elu"
    assert paper.ppo.normalize_obs and paper.ppo.normalize_value and paper.ppo.entropy_coef == 0


def test_overrides_are_coerced():
    cfg = presets.make_config(
        "smoke",
        [
            "ppo.learning_rate=1e-3",
            "train.total_steps=1e5",
            "ppo.advantage_mixing=true",
            "network.actor_hidden=32,16",
            "train.phase1_reward=none",
            "train.obs_key=privileged_history",
            "env.obstacles=false",
        ],
    )
    assert cfg.ppo.learning_rate == 1e-3
    assert cfg.train.total_steps == 100_000 and isinstance(cfg.train.total_steps, int)
    assert cfg.ppo.advantage_mixing is True
    assert cfg.network.actor_hidden == (32, 16)
    assert cfg.train.phase1_reward is None
    assert cfg.train.obs_key == "privileged_history"
    assert cfg.env["obstacles"] is False


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo.learnin_rate=1", "no ppo field 'learnin_rate'; did you mean learning_rate"),
        ("foo.bar=1", "unknown config section 'foo'"),
        ("ppo.learning_rate=fast", "expected a float"),
        ("train.num_envs=1.5", "expected an int"),
        ("ppo.clip_value=maybe", "expected a bool"),
        ("learning_rate=1", "needs a section"),
        ("ppo.learning_rate", "section.field=value"),
        ("ppo.minibatch_size=1000", "must divide the rollout"),
        ("env.no_such_field=1", "no EnvConfig field 'no_such_field'; --print-config lists"),
        ("env.ball_sped=1", "no EnvConfig field 'ball_sped'; did you mean ball_speed"),
        ("train.matmul_precision=tf32", "must be one of default, high, highest"),
    ],
)
def test_bad_overrides_raise(override, message):
    with pytest.raises(config.ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        presets.make_config("smoke", [override])


def test_json_round_trip():
    cfg = presets.make_config("fast", ["train.phase1_reward=0.5", "env.ball_speed=1.0"])
    text = config.to_json(cfg)
    json.loads(text)
    assert config.from_json(text) == cfg


def test_matmul_precision_is_float32_and_older_runs_keep_theirs():
    """New runs train at float32 ('highest'); a config saved before the field existed was
    trained at JAX's default (TF32 on a GPU) and reads back as that."""
    cfg = presets.make_config("teacher")
    assert cfg.train.matmul_precision == "highest"
    saved = config.to_dict(cfg)
    del saved["train"]["matmul_precision"]
    assert config.from_dict(saved).train.matmul_precision == "default"
    assert config.from_dict(config.to_dict(cfg)) == cfg


def test_teacher_preset_is_teacher_v3_and_v2_keeps_its_name():
    """The teacher preset is v3: v2's whole recipe with the approach and tree-proximity terms
    and a phase 1 of 20 M steps; v2 stays reachable by name, as it was trained."""
    v2, v3 = presets.make_config("teacher-v2"), presets.make_config("teacher")
    assert v3.preset == "teacher" and v2.preset == "teacher-v2"
    assert v3.env == {**v2.env, "approach_scale": 0.5, "tree_proximity_scale": 1.0}
    assert (v2.train.phase1_steps, v2.train.penalty_ramp_steps) == (60_000_000, 40_000_000)
    assert (v3.train.phase1_steps, v3.train.penalty_ramp_steps) == (20_000_000, 20_000_000)
    assert (
        dataclasses.replace(v3.train, phase1_steps=60_000_000, penalty_ramp_steps=40_000_000)
        == v2.train
    )
    assert (v3.network, v3.ppo, v3.roa) == (v2.network, v2.ppo, v2.roa)


def test_teacher_v2_preset_holds_its_whole_recipe():
    """The teacher-v2 preset holds the whole v2 recipe: no override is needed to reproduce it."""
    from pentapede.config import PENALTY_SCALES, make_config
    from teacher.config import phase_env_overrides

    cfg = presets.make_config("teacher-v2")
    env = make_config(**cfg.env)  # every env entry is an EnvConfig field with a valid value
    assert env.action_mode == "offset" and cfg.network.init_log_std == -1.5
    assert env.tree_contact_ends_episode and env.arm_hit_ends_episode
    assert all(getattr(env, name) > 0 for name in PENALTY_SCALES if name != "tree_proximity_scale")
    assert env.reward == "eq2" and env.obstacles and env.moving_ball
    # fast's PPO settings with a floor on the action std (issue 19)
    assert cfg.ppo == dataclasses.replace(presets.fast_config().ppo, min_log_std=-2.5)
    # Phase 1: the still ball without the penalties, the terminations kept.
    phase1 = make_config(**phase_env_overrides(cfg, 1))
    assert not phase1.moving_ball and phase1.tree_contact_ends_episode
    assert all(getattr(phase1, name) == 0 for name in PENALTY_SCALES)
    assert make_config(**phase_env_overrides(cfg, 2)) == env
