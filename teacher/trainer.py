"""The teacher training loop: a plain Python loop around the jitted PPO iteration.

It owns what must not be traced: phases (a stationary ball, then the moving ball, each
its own env and compiled iteration), logging, checkpoints, the wall-clock budget and
NaN safety. Keys: everything derives from `train.seed`; the training key lives in the
TrainingState; env resets and evaluations use keys folded from the seed by phase and
iteration, so no key is used twice and a resumed run draws the same numbers.

Resume exactness: the checkpoint holds the whole TrainingState and the VecEnv state's
integration part (env_state.msgpack: what the next step reads, see
pentapede.vec_env.integration_state), so "1 iteration, resume, 3 more" runs the same
computation as "4 in one go" from the same arrays.

Several processes (teacher/distributed.py) run this loop in step: each reads the
checkpoint it resumes from, only process 0 writes files, and decisions taken from a
local clock (the wall-clock budget) are process 0's.
"""

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from pentapede import evaluation, matmul_precision
from pentapede.config import make_config as make_env_config
from pentapede.vec_env import from_integration_state, integration_state
from teacher import acting, checkpoint, distributed, ppo, report
from teacher import config as config_lib
from teacher.config import phase_env_overrides
from teacher.normalizer import rebase
from teacher.schedules import mixing_beta, penalty_weight

ProgressFn = Callable[[int, dict[str, float]], None]


def under_matmul_precision(train_fn: Callable) -> Callable:
    """``train_fn(cfg or cfgs, ...)`` with every program it traces, physics and networks,
    at the config's train.matmul_precision (a population's members share it)."""

    @functools.wraps(train_fn)
    def wrapped(cfgs, *args, **kwargs):
        one = isinstance(cfgs, config_lib.Config)
        members = [cfgs] if one else list(cfgs)
        # no member: train_fn refuses the empty population in its own words
        precision = members[0].train.matmul_precision if members else None
        with matmul_precision.at(precision):
            return train_fn(cfgs if one else members, *args, **kwargs)

    return wrapped


class TrainingDiverged(RuntimeError):
    """A loss or the params went non-finite; no checkpoint was written for it."""


@dataclasses.dataclass
class TrainResult:
    """What `train` leaves behind (host arrays)."""

    training_state: ppo.TrainingState
    counters: dict
    history: list[dict]
    directory: Path | None
    stopped_early: bool
    resumed_envs: str | None = None  # a resume's: "restored" (exact) or "restarted"; fresh: None


def _default_env_fns() -> tuple[Callable, Callable]:
    import pentapede

    return pentapede.make_env, pentapede.VecEnv


@dataclasses.dataclass
class _Phase:
    """An env and the functions compiled for it."""

    number: int
    env: Any
    spec: ppo.EnvSpec
    vec: Any
    reset_fn: Callable
    epoch_fn: Callable
    eval_fn: Callable | None
    meta: dict


# The in-training evaluation's prefix per latent: an ROA teacher is evaluated on z (the
# oracle, what it trains on) and on z_hat (adapted, what a robot runs), from the same keys.
EVAL_PREFIXES = {"oracle": "eval", "adapted": "eval_adapted"}


def eval_latents(cfg: config_lib.Config) -> tuple[str, ...]:
    """The latents the in-training evaluation runs its episodes on, one pass each."""
    return tuple(EVAL_PREFIXES) if cfg.roa.enabled else ("oracle",)


def _make_eval_fn(cfg: config_lib.Config, spec: ppo.EnvSpec, env: Any, mesh) -> Callable:
    """jitted (training_state, key) -> {latent: the episode sums (pentapede.evaluation)} of
    `train.eval_envs` deterministic episodes, each run whole from a fresh reset; latents
    ``oracle`` and, with ROA, ``adapted``."""
    p, t = cfg.ppo, cfg.train
    active = jnp.asarray(spec.active_mask)
    local = t.eval_envs // mesh.devices.size
    actors = {latent: ppo.make_networks(cfg, spec, latent)[0] for latent in eval_latents(cfg)}

    def sums_of(actor, ts, keys):
        def act(state, ts):
            return acting.deterministic_action(
                actor.apply,
                ts.params["actor"],
                ts.obs_stats["actor"],
                acting.observation(state.obs, t.obs_key),
                active,
                p.normalize_obs,
                p.obs_clip,
            )

        sums = evaluation.episode_sums(env, act, keys, ts)
        # the joint-speed histogram summed per device: [1, bins], not [envs, bins]
        return {**sums, "speed_hist": jnp.sum(sums["speed_hist"], 0, keepdims=True)}

    def run(ts, key):
        key = jax.random.fold_in(key, jax.lax.axis_index(ppo.AXIS))
        keys = jax.random.split(key, local)
        return {latent: sums_of(actor, ts, keys) for latent, actor in actors.items()}

    return jax.jit(
        jax.shard_map(run, mesh=mesh, in_specs=(P(), P()), out_specs=P(ppo.AXIS), check_vma=False)
    )


def eval_metrics(sums: dict) -> dict[str, float]:
    """eval/<name> (and an ROA teacher's eval_adapted/<name>) of
    pentapede.evaluation.summarize; a None figure (xy_distance when no episode lasted 5 s) is
    left out."""
    out = {}
    for latent, latent_sums in sums.items():
        summary = evaluation.summarize(distributed.to_host(latent_sums))  # gathered
        prefix = EVAL_PREFIXES[latent]
        out.update({f"{prefix}/{k}": float(v) for k, v in summary.items() if v is not None})
    return out


_PHASE_CACHE: dict[tuple, _Phase] = {}


def phase_cache_key(cfg, number, mesh, *extra) -> tuple:
    """What a phase's compiled functions depend on: the config but for the train section's
    budget, seed and the like, the phase, the devices, and `extra`."""
    t = cfg.train
    return (
        config_lib.to_json(dataclasses.replace(cfg, train=config_lib.TrainConfig())),
        (t.num_envs, t.horizon, t.obs_key, t.critic_obs_key, t.eval_every > 0, t.eval_envs),
        number,
        tuple(d.id for d in mesh.devices.flat),
        *extra,
    )


def _build_phase(cfg, number, mesh, make_env_fn, make_vec_fn) -> _Phase:
    """The phase's env and compiled functions, shared by train() calls in one process
    (tests, resume-in-process) when nothing they depend on differs."""
    key = phase_cache_key(cfg, number, mesh, make_env_fn, make_vec_fn)
    if key not in _PHASE_CACHE:
        if len(_PHASE_CACHE) >= 4:
            _PHASE_CACHE.pop(next(iter(_PHASE_CACHE)))
        _PHASE_CACHE[key] = _new_phase(cfg, number, mesh, make_env_fn, make_vec_fn)
    return _PHASE_CACHE[key]


def _new_phase(cfg, number, mesh, make_env_fn, make_vec_fn) -> _Phase:
    env = make_env_fn(**phase_env_overrides(cfg, number))
    spec = ppo.env_spec(env, cfg)
    vec = make_vec_fn(env, cfg.train.num_envs // mesh.devices.size)
    eval_fn = _make_eval_fn(cfg, spec, env, mesh) if cfg.train.eval_every > 0 else None
    return _Phase(
        number=number,
        env=env,
        spec=spec,
        vec=vec,
        reset_fn=ppo.make_reset_fn(vec, mesh),
        epoch_fn=ppo.make_training_epoch(cfg, spec, vec, mesh),
        eval_fn=eval_fn,
        meta=checkpoint.make_meta(cfg, env, spec),
    )


def _env_key(cfg: config_lib.Config, phase: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), 100 + phase)


def _eval_key(cfg: config_lib.Config, iteration: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed + 1), iteration)


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def out_of_time(
    max_minutes: float | None, iter_times: list, elapsed_s: float, save_s: float, extra_s=0.0
) -> bool:
    """Whether one more iteration (and ``extra_s``, e.g. a compile ahead) and two saves would
    end past ``max_minutes``; the min over recent iterations, since a compile is no guide."""
    if max_minutes is None or not iter_times:
        return False
    projected = elapsed_s + 1.5 * min(iter_times[-3:]) + 2 * save_s + 5 + extra_s
    return projected > 60 * max_minutes


def eval_seconds_guess(cfg: config_lib.Config, iter_times: list, last_eval_s: float | None):
    """Seconds the next evaluation may take: the last one's, or, before the first (which
    compiles), the first iteration's time (a compile) plus a bound on the episode: its
    steps run one after another, each no slower than one of an iteration's horizon (known
    once an iteration has run without compiling); an ROA teacher's runs its episodes twice
    (oracle and adapted)."""
    if last_eval_s is not None:
        return last_eval_s
    passes = len(eval_latents(cfg))
    if len(iter_times) < 2:
        return passes * iter_times[0]
    episode_steps = make_env_config(**cfg.env).episode_steps
    return passes * (iter_times[0] + episode_steps * min(iter_times[1:]) / cfg.train.horizon)


def eta_s(iter_times: list, iterations_left: int) -> float:
    """Seconds left at the mean of the last 10 iterations, the first (a compile) left out."""
    recent = iter_times[-10:]
    return iterations_left * float(np.mean(recent[1:] if len(recent) > 1 else recent))


def non_finite(metrics: dict) -> str | None:
    """What of an iteration's metrics is not finite (loss names, or "params"), or None."""
    bad = [k for k, v in metrics.items() if k.startswith("loss/") and not math.isfinite(v)]
    if bad or metrics["train/params_finite"] < 1.0:
        return ", ".join(bad) if bad else "params"
    return None


def without_empty_episodes(metrics: dict, prefix: str = "train") -> dict:
    """``metrics`` less its ``{prefix}/episode/`` means when no episode ended (they are 0/0)."""
    if metrics[f"{prefix}/episodes"] != 0:
        return metrics
    return {k: v for k, v in metrics.items() if not k.startswith(f"{prefix}/episode/")}


def progress_line(it: int, total_it: int, record: dict, eta_s: float) -> str:
    """One console line per iteration."""
    ret = record.get("train/episode/return")
    ret_s = f"{ret:8.2f}" if ret is not None else "       -"
    return (
        f"it {it:5d}/{total_it} ph{record['phase']} steps {record['env_steps']:>12,d} "
        f"| {record['train/env_steps_per_s']:9,.0f} st/s | return {ret_s} "
        f"| r/step {record['train/reward']:.4f} | in_view {record.get('train/in_view', 0.0):.2f} "
        f"| kl {record['loss/kl']:.4f} lr {record['train/learning_rate']:.1e} "
        f"| ETA {_fmt_eta(eta_s)}"
    )


@under_matmul_precision
def train(
    cfg: config_lib.Config,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    init_from: str | Path | None = None,
    max_minutes: float | None = None,
    max_iterations: int | None = None,
    progress_fn: ProgressFn | None = None,
    log_fn: Callable[[str], None] | None = print,
    make_env_fn: Callable | None = None,
    make_vec_fn: Callable | None = None,
) -> TrainResult:
    """Train a teacher; checkpoint to `out_dir` (None = no files).

    resume: continue the run in `out_dir` exactly (its checkpoint and env state).
    init_from: start from another run's params and normalisers (fresh optimiser, counters).
    max_minutes: stop with a checkpoint before this much wall time has passed.
    max_iterations: stop (with a checkpoint) after this many iterations of this call.
    progress_fn(env_steps, metrics) is called after every iteration.
    """
    t_start = time.monotonic()
    default_env, default_vec = _default_env_fns() if make_env_fn is None else (None, None)
    make_env_fn = make_env_fn or default_env
    make_vec_fn = make_vec_fn or default_vec
    num_dev = cfg.train.num_devices or len(jax.devices())
    config_lib.validate(cfg, num_dev)
    mesh = ppo.make_mesh(num_dev)
    out = Path(out_dir) if out_dir is not None else None
    if resume and out is None:
        raise ValueError("resume needs out_dir")
    batch = cfg.train.num_envs * cfg.train.horizon
    total_it = config_lib.iterations(cfg)

    if not resume and out is not None and distributed.is_main():
        checkpoint.start_fresh(out)
    saved = checkpoint.load_checkpoint(out) if resume else None
    counters = (
        dict(saved.counters)
        if saved
        else {
            "iteration": 0,
            "env_steps": 0,
            "phase": 1 if cfg.train.phase1_steps > 0 else 2,
            "recent_rewards": [],
        }
    )
    phase = _build_phase(cfg, counters["phase"], mesh, make_env_fn, make_vec_fn)

    template = ppo.init_training_state(
        cfg, phase.spec, jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), 0)
    )
    resumed_envs = "restored" if saved else None  # "restarted" below if no env state fits
    if saved:
        checkpoint.check_compatible(saved.meta, phase.meta, str(out))
        ts = checkpoint.restore_into(template, saved.training_state, "training state", out)
        key = _env_key(cfg, phase.number)
        shapes = jax.eval_shape(lambda k: integration_state(phase.reset_fn(k)), key)
        try:
            host_env = checkpoint.load_env_state(out, shapes, counters["iteration"])
            saved_env = distributed.put(host_env, ppo.env_sharding(mesh))
            env_state = from_integration_state(saved_env, phase.reset_fn(key))
        except checkpoint.CheckpointError as e:
            if isinstance(e, checkpoint.CheckpointMismatchError):
                raise
            if log_fn:
                log_fn(f"warning: {e}; envs restart (this resume is not exact)")
            key = jax.random.fold_in(_env_key(cfg, phase.number), counters["iteration"])
            env_state = phase.reset_fn(key)
            resumed_envs = "restarted"
        if distributed.is_main():
            checkpoint.truncate_metrics(out, counters["iteration"])
    else:
        ts = template
        if init_from is not None:
            src = checkpoint.load_checkpoint(init_from)
            checkpoint.check_compatible(src.meta, phase.meta, str(init_from))
            loaded = checkpoint.restore_into(template, src.training_state, "policy", init_from)
            lr = cfg.train.init_from_lr or cfg.ppo.learning_rate
            ts = ts.replace(
                params=loaded.params,
                obs_stats=loaded.obs_stats,
                value_stats=loaded.value_stats,
                lr=jnp.asarray(lr, jnp.float32),
            )
        env_state = phase.reset_fn(_env_key(cfg, phase.number))
    ts = ppo.replicate(ts, mesh)

    history: list[dict] = []
    last_ckpt_it = counters["iteration"]
    last_env_it = counters["iteration"] if resume else -1
    iter_times: list[float] = []
    save_time = 0.0
    last_eval_s = None  # seconds of this process's last evaluation (None: not yet compiled)
    calls = 0
    stopped_early = False

    def save(ts_dev, env_dev, final):
        nonlocal save_time, last_ckpt_it, last_env_it
        if out is None:
            return
        t0 = time.monotonic()
        mode = cfg.train.save_env_state
        keep_env = mode == "always" or (mode == "final" and final)
        # gathering the env state is a collective: every process takes part, 0 writes
        env_host = distributed.to_host(integration_state(env_dev)) if keep_env else None
        if distributed.is_main():
            checkpoint.save_checkpoint(out, cfg, ts_dev, counters, phase.meta, env_host)
            report.plot_curves(out / checkpoint.METRICS, out / checkpoint.CURVES)
        if keep_env:
            last_env_it = counters["iteration"]
        save_time = time.monotonic() - t0
        last_ckpt_it = counters["iteration"]

    last_env_it = counters["iteration"] if resume else -1

    while counters["env_steps"] < cfg.train.total_steps:
        if max_iterations is not None and calls >= max_iterations:
            stopped_early = True
            break
        switching = phase.number == 1 and _phase1_done(cfg, counters)
        if max_minutes is not None and iter_times:  # every process asks process 0 alike
            # what the next iteration compiles or runs besides itself: the new phase's
            # programs (about what this process's first iteration took), an evaluation
            extra = iter_times[0] if switching else 0.0
            if (
                phase.eval_fn is not None
                and (counters["iteration"] + 1) % cfg.train.eval_every == 0
            ):
                extra += eval_seconds_guess(cfg, iter_times, None if switching else last_eval_s)
            elapsed = time.monotonic() - t_start
            late = out_of_time(max_minutes, iter_times, elapsed, save_time, extra)
            if distributed.from_main(late):
                stopped_early = True
                break
        if switching:
            old_meta = phase.meta
            phase = _build_phase(cfg, 2, mesh, make_env_fn, make_vec_fn)
            checkpoint.check_compatible(old_meta, phase.meta, "of phase 1 (for phase 2)")
            counters["phase"] = 2
            counters["phase2_start"] = counters["env_steps"]
            counters["recent_rewards"] = []
            env_state = phase.reset_fn(_env_key(cfg, 2))
            host = jax.device_get(ts)  # the return statistics weigh as one rollout
            ts = ppo.replicate(host.replace(value_stats=rebase(host.value_stats, batch)), mesh)
            last_eval_s = None
            if log_fn:
                log_fn(f"phase 2 (moving ball) from env step {counters['env_steps']:,}")

        beta = mixing_beta(counters["env_steps"], cfg.train.total_steps, cfg.ppo.mix_ramp_fraction)
        t0 = time.monotonic()
        weight = penalty_weight(cfg, counters)
        ts, env_state, metrics = phase.epoch_fn(
            ts, env_state, jnp.float32(beta), jnp.float32(weight)
        )
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        metrics["train/penalty_weight"] = weight
        dt = time.monotonic() - t0
        iter_times.append(dt)
        calls += 1
        counters["iteration"] += 1
        counters["env_steps"] += batch
        it = counters["iteration"]

        what = non_finite(metrics)
        if what is not None:
            where = f"; last good checkpoint: {out} (iteration {last_ckpt_it})" if out else ""
            raise TrainingDiverged(f"non-finite {what} at iteration {it}{where}")

        metrics = without_empty_episodes(metrics)
        counters["recent_rewards"] = (counters["recent_rewards"] + [metrics["train/reward"]])[
            -cfg.train.phase_window :
        ]
        if phase.eval_fn is not None and it % cfg.train.eval_every == 0:
            t_eval = time.monotonic()
            metrics.update(eval_metrics(phase.eval_fn(ts, _eval_key(cfg, it))))
            metrics["eval/seconds"] = last_eval_s = time.monotonic() - t_eval
        metrics["train/env_steps_per_s"] = batch / dt
        metrics["train/iteration_s"] = dt
        record = {
            "iteration": it,
            "env_steps": counters["env_steps"],
            "phase": phase.number,
            "time_s": round(time.monotonic() - t_start, 3),
            **metrics,
        }
        history.append(record)
        if out is not None and distributed.is_main():
            report.append_metrics(out / checkpoint.METRICS, record)
        if progress_fn is not None:
            progress_fn(counters["env_steps"], metrics)
        if log_fn:
            log_fn(progress_line(it, total_it, record, eta_s(iter_times, total_it - it)))
        if it % cfg.train.checkpoint_every == 0:
            last = counters["env_steps"] >= cfg.train.total_steps
            save(
                ts,
                env_state,
                final=last or (max_iterations is not None and calls >= max_iterations),
            )

    if out is not None and distributed.from_main(
        counters["iteration"] != last_ckpt_it
        or not (out / checkpoint.CHECKPOINT).exists()
        or (cfg.train.save_env_state == "final" and last_env_it != counters["iteration"])
    ):
        save(ts, env_state, final=True)
    return TrainResult(
        training_state=jax.device_get(ts),
        counters=dict(counters),
        history=history,
        directory=out,
        stopped_early=stopped_early,
        resumed_envs=resumed_envs,
    )


def _phase1_done(cfg: config_lib.Config, counters: dict) -> bool:
    """Switch to the moving ball after the budget, or at the reward level if one is set."""
    if counters["env_steps"] >= cfg.train.phase1_steps:
        return True
    level = cfg.train.phase1_reward
    recent = counters["recent_rewards"]
    enough = level is not None and len(recent) >= cfg.train.phase_window
    return enough and float(np.mean(recent)) >= level
