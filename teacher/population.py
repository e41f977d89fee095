"""Several runs of one recipe in one process: the PPO iteration vmapped over a population.

A population is K configs that differ only in `train.seed` (purejaxrl's vmap over seeds),
`network.init_log_std` and the reward scales (teacher/population_configs.py: the env state
carries each term's scale, so recipe variants that differ in them share one program, as
scripts/screen_recipes.py screens them). Every array of the training state and of the env
state gets a leading [K] axis, and the jitted iteration is `ppo.make_epoch_fn` vmapped over
that axis inside the trainer's shard_map over local devices (each member's env batch is
split along axis 1). On a GPU that one run leaves half idle, K runs fill it:
`benchmarks/bench_population.py` measures it.

Each member keeps its own run directory in the trainer's layout (checkpoint.msgpack,
env_state.msgpack, config.json, metrics.jsonl with the trainer's records), so a member
can be resumed alone by `trainer.train`, in another population that has reached the same
iteration, or evaluated by scripts/evaluate.py. Its keys derive from its own seed exactly
as in `trainer.train`, so it computes what it would compute trained alone
(tests/test_experiments.py and tests/test_screening.py check this). A population of one
*is* `trainer.train`. A member's records hold its own share: `train/env_steps_per_s` is
num_envs x horizon over the population's iteration time (the process does K times that).

Limits: one process (several local devices are fine); phases switch on the budget alone
(`train.phase1_reward` must be None, or the members would switch apart); no periodic
evaluation (`train.eval_every` = 0: scripts/run_experiments.py evaluates the final policies).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from pentapede.vec_env import from_integration_state, integration_state
from teacher import checkpoint, ppo, report, trainer
from teacher import config as config_lib
from teacher.normalizer import rebase
from teacher.population_configs import check_population, member_scales, shared_config
from teacher.schedules import mixing_beta, penalty_weight


class PopulationDiverged(trainer.TrainingDiverged):
    """Some members went non-finite. The others were checkpointed at this iteration;
    `members` are the indices of those that diverged (their last good checkpoint stays);
    `resumed_envs` is every member's, as TrainResult.resumed_envs says it."""

    def __init__(self, message: str, members: list[int], resumed_envs: list[str | None]):
        super().__init__(message)
        self.members = members
        self.resumed_envs = resumed_envs


def member_sharding(mesh: Mesh) -> NamedSharding:
    """The population's env-state layout: [K, B, ...], each member's batch split over devices."""
    return NamedSharding(mesh, P(None, ppo.AXIS))


def make_population_reset(vec: Any, mesh: Mesh) -> Callable[[jax.Array, dict], Any]:
    """jitted (keys [K, 2], scales {term: [K]}) -> env state [K, num_envs, ...]: member k's is
    what `ppo.make_reset_fn(vec, mesh)(keys[k])` gives, with member k's reward scales."""

    def reset(keys, scales):
        dev = jax.lax.axis_index(ppo.AXIS)

        def one(key, scale):
            state = vec.reset(jax.random.fold_in(key, dev), stagger=True)
            shape = state.reward.shape
            own = {k: jnp.broadcast_to(v, shape) for k, v in scale.items()}
            return state.replace(info={**state.info, "reward_scales": own})

        return ppo._strong(jax.vmap(one)(keys, scales))

    sharded = jax.shard_map(
        reset, mesh=mesh, in_specs=(P(), P()), out_specs=P(None, ppo.AXIS), check_vma=False
    )
    return jax.jit(sharded, out_shardings=member_sharding(mesh))


def make_population_epoch(cfg: config_lib.Config, spec: ppo.EnvSpec, vec: Any, mesh: Mesh):
    """jitted (training_state [K], env_state [K, B], beta, penalty_weight) -> same + metrics
    [K]: the trainer's iteration vmapped over the members (both states donated)."""
    epoch = jax.vmap(
        ppo.make_epoch_fn(cfg, spec, vec, mesh.devices.size), in_axes=(0, 0, None, None)
    )
    specs = (P(), P(None, ppo.AXIS), P())
    sharded = jax.shard_map(
        epoch, mesh=mesh, in_specs=(*specs, P()), out_specs=specs, check_vma=False
    )
    replicated = NamedSharding(mesh, P())
    return jax.jit(
        sharded,
        donate_argnums=(0, 1),
        out_shardings=(replicated, member_sharding(mesh), replicated),
    )


@dataclasses.dataclass
class _Phase:
    """A phase's env and the functions compiled for a population of `size`."""

    number: int
    spec: ppo.EnvSpec
    reset_fn: Callable
    epoch_fn: Callable
    meta: dict


_PHASES: dict[tuple, _Phase] = {}


def _build_phase(cfg, number, size, mesh, make_env_fn, make_vec_fn) -> _Phase:
    """The phase for a population, cached per process as trainer._build_phase does."""
    key = trainer.phase_cache_key(cfg, number, mesh, size, make_env_fn, make_vec_fn)
    if key not in _PHASES:
        if len(_PHASES) >= 4:
            _PHASES.pop(next(iter(_PHASES)))
        env = make_env_fn(**config_lib.phase_env_overrides(cfg, number))
        spec = ppo.env_spec(env, cfg)
        vec = make_vec_fn(env, cfg.train.num_envs // mesh.devices.size)
        _PHASES[key] = _Phase(
            number=number,
            spec=spec,
            reset_fn=make_population_reset(vec, mesh),
            epoch_fn=make_population_epoch(cfg, spec, vec, mesh),
            meta=checkpoint.make_meta(cfg, env, spec),
        )
    return _PHASES[key]


def stack(trees: Sequence[Any]) -> Any:
    """Host pytrees of one structure -> one pytree with a leading member axis."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def member(tree: Any, k: int) -> Any:
    """Member k's slice of a stacked pytree."""
    return jax.tree.map(lambda x: x[k], tree)


@trainer.under_matmul_precision
def train_population(
    cfgs: Sequence[config_lib.Config],
    out_dirs: Sequence[str | Path] | None = None,
    *,
    resume: bool = False,
    max_minutes: float | None = None,
    max_iterations: int | None = None,
    log_fn: Callable[[str], None] | None = print,
    make_env_fn: Callable | None = None,
    make_vec_fn: Callable | None = None,
) -> list[trainer.TrainResult]:
    """Train the members of `cfgs` together; member k checkpoints to out_dirs[k].

    The arguments mean what they mean to `trainer.train`; resume needs every member's
    checkpoint at the same iteration. Raises PopulationDiverged if a member goes non-finite.
    """
    cfgs = list(cfgs)
    dirs = [None] * len(cfgs) if out_dirs is None else [Path(d) for d in out_dirs]
    if len(dirs) != len(cfgs):
        raise ValueError(f"{len(cfgs)} configs but {len(dirs)} run directories")
    check_population(cfgs)
    if len(cfgs) == 1:
        return [
            trainer.train(
                cfgs[0],
                dirs[0],
                resume=resume,
                max_minutes=max_minutes,
                max_iterations=max_iterations,
                log_fn=log_fn,
                make_env_fn=make_env_fn,
                make_vec_fn=make_vec_fn,
            )
        ]
    if resume and None in dirs:
        raise ValueError("resume needs every member's run directory")
    if make_env_fn is None:
        make_env_fn, make_vec_fn = trainer._default_env_fns()
    run = _Population(cfgs, dirs, make_env_fn, make_vec_fn, log_fn)
    return run.train(resume, max_minutes, max_iterations)


class _Population:
    """The state of one train_population call (what trainer.train keeps in locals)."""

    def __init__(self, cfgs, dirs, make_env_fn, make_vec_fn, log_fn):
        self.cfgs, self.dirs, self.log_fn = cfgs, dirs, log_fn
        self.make_env_fn, self.make_vec_fn = make_env_fn, make_vec_fn
        self.t_start = time.monotonic()
        self.shared = cfg = shared_config(cfgs)
        num_dev = cfg.train.num_devices or len(jax.devices())
        config_lib.validate(cfg, num_dev)
        self.mesh = ppo.make_mesh(num_dev)
        self.size = len(cfgs)
        self.batch = cfg.train.num_envs * cfg.train.horizon
        self.total_it = config_lib.iterations(cfg)
        self.histories: list[list[dict]] = [[] for _ in cfgs]
        self.last_ckpt_it = self.last_env_it = -1
        self.save_time = 0.0

    def _phase(self, number: int) -> _Phase:
        args = (self.size, self.mesh, self.make_env_fn, self.make_vec_fn)
        return _build_phase(self.shared, number, *args)

    def _log(self, text: str) -> None:
        if self.log_fn:
            self.log_fn(text)

    # ------------------------------------------------------------------ start
    def _start(self, resume: bool) -> None:
        """Counters, training state [K] and env state [K, B] of a fresh or resumed start."""
        cfgs, dirs = self.cfgs, self.dirs
        saved = [checkpoint.load_checkpoint(d) for d in dirs] if resume else None
        if saved:
            marks = {
                tuple(s.counters[k] for k in ("iteration", "env_steps", "phase")) for s in saved
            }
            if len(marks) != 1:
                raise checkpoint.CheckpointError(
                    "population members are at different iterations: "
                    + ", ".join(
                        f"{d} at {s.counters['iteration']}"
                        for d, s in zip(dirs, saved, strict=True)
                    )
                )
            first = saved[0].counters
            self.counters = {k: first[k] for k in ("iteration", "env_steps", "phase")}
            self.recent = [list(s.counters["recent_rewards"]) for s in saved]
        else:
            phase = 1 if self.shared.train.phase1_steps > 0 else 2
            self.counters = {"iteration": 0, "env_steps": 0, "phase": phase}
            self.recent = [[] for _ in cfgs]
        self.phase = self._phase(self.counters["phase"])
        members = []
        for k, cfg in enumerate(cfgs):
            key = jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed), 0)
            ts = ppo.init_training_state(cfg, self.phase.spec, key)
            if saved:
                checkpoint.check_compatible(saved[k].meta, self.phase.meta, str(dirs[k]))
                ts = checkpoint.restore_into(ts, saved[k].training_state, "training state", dirs[k])
            members.append(jax.device_get(ts))
        self.ts = ppo.replicate(stack(members), self.mesh)
        self.resumed_envs = [None] * self.size  # per member, as TrainResult.resumed_envs
        if saved:
            self.env_state = self._restored_env_state()
            for d in dirs:
                checkpoint.truncate_metrics(d, self.counters["iteration"])
            self.last_ckpt_it = self.last_env_it = self.counters["iteration"]
        else:
            self.env_state = self._reset_all(self.phase.number)
            for d in dirs:
                if d is not None:
                    checkpoint.start_fresh(d)

    def _reset_all(self, phase: int) -> Any:
        keys = jnp.stack([trainer._env_key(cfg, phase) for cfg in self.cfgs])
        return self.phase.reset_fn(keys, member_scales(self.cfgs, phase))

    def _member_env_shapes(self, key: jax.Array) -> Any:
        """Shapes of one member's integration state (what env_state.msgpack holds)."""
        keys = jnp.stack([key] * self.size)
        scales = member_scales(self.cfgs, self.phase.number)
        whole = jax.eval_shape(lambda ks: integration_state(self.phase.reset_fn(ks, scales)), keys)
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), whole)

    def _restored_env_state(self) -> Any:
        """Each member's saved env state, as trainer.train restores it; a member without
        one restarts its envs from the key trainer.train would use (and says so)."""
        it, number = self.counters["iteration"], self.phase.number
        keys, saved = [], []
        for cfg, d in zip(self.cfgs, self.dirs, strict=True):
            key = trainer._env_key(cfg, number)
            try:
                saved.append(checkpoint.load_env_state(d, self._member_env_shapes(key), it))
            except checkpoint.CheckpointMismatchError:
                raise
            except checkpoint.CheckpointError as e:
                self._log(f"warning: {e}; envs restart (this resume is not exact)")
                key = jax.random.fold_in(key, it)
                saved.append(None)
            keys.append(key)
        self.resumed_envs = ["restarted" if s is None else "restored" for s in saved]
        fresh = self.phase.reset_fn(jnp.stack(keys), member_scales(self.cfgs, number))
        if all(s is None for s in saved):
            return fresh
        own = jax.device_get(integration_state(fresh))
        parts = [s if s is not None else member(own, k) for k, s in enumerate(saved)]
        placed = jax.device_put(stack(parts), member_sharding(self.mesh))
        return from_integration_state(placed, fresh)

    # ------------------------------------------------------------------- save
    def _member_counters(self, k: int) -> dict:
        return {**self.counters, "recent_rewards": self.recent[k]}

    def _save(self, final: bool, skip: Sequence[int] = ()) -> None:
        """Checkpoint every member not in `skip`; curves are drawn at the final save only."""
        if self.dirs[0] is None:
            return
        t0 = time.monotonic()
        mode = self.shared.train.save_env_state
        keep_env = mode == "always" or (mode == "final" and final)
        ts = jax.device_get(self.ts)
        env = jax.device_get(integration_state(self.env_state)) if keep_env else None
        for k, (cfg, d) in enumerate(zip(self.cfgs, self.dirs, strict=True)):
            if k in skip:
                continue
            env_k = member(env, k) if keep_env else None
            counters = self._member_counters(k)
            checkpoint.save_checkpoint(d, cfg, member(ts, k), counters, self.phase.meta, env_k)
            if final:
                report.plot_curves(d / checkpoint.METRICS, d / checkpoint.CURVES)
        if keep_env:
            self.last_env_it = self.counters["iteration"]
        self.last_ckpt_it = self.counters["iteration"]
        self.save_time = time.monotonic() - t0

    # ------------------------------------------------------------------- loop
    def _out_of_time(self, max_minutes, iter_times, extra_s=0.0) -> bool:
        """trainer.train's rule, plus `extra_s` (a compile ahead) in the projection."""
        elapsed = time.monotonic() - self.t_start
        return trainer.out_of_time(max_minutes, iter_times, elapsed, self.save_time, extra_s)

    def _switch_to_phase2(self) -> None:
        old_meta = self.phase.meta
        self.phase = self._phase(2)
        checkpoint.check_compatible(old_meta, self.phase.meta, "of phase 1 (for phase 2)")
        self.counters["phase"] = 2
        self.counters["phase2_start"] = self.counters["env_steps"]
        self.recent = [[] for _ in self.cfgs]
        self.env_state = self._reset_all(2)
        host = jax.device_get(self.ts)  # the return statistics weigh as one rollout
        self.ts = ppo.replicate(
            host.replace(value_stats=rebase(host.value_stats, self.batch)), self.mesh
        )
        self._log(f"phase 2 (moving ball) from env step {self.counters['env_steps']:,}")

    def _records(self, metrics: dict, dt: float) -> tuple[list[dict], dict[int, str]]:
        """Per-member records as trainer.train writes them, and member -> what diverged."""
        it = self.counters["iteration"]
        records, bad = [], {}
        window = self.shared.train.phase_window
        for k in range(self.size):
            m = {name: float(v[k]) for name, v in metrics.items()}
            what = trainer.non_finite(m)
            if what is not None:
                bad[k] = f"seed {self.cfgs[k].train.seed}: non-finite {what} at iteration {it}"
            m = trainer.without_empty_episodes(m)
            self.recent[k] = (self.recent[k] + [m["train/reward"]])[-window:]
            m["train/env_steps_per_s"] = self.batch / dt
            m["train/iteration_s"] = dt
            record = {
                "iteration": it,
                "env_steps": self.counters["env_steps"],
                "phase": self.phase.number,
                "time_s": round(time.monotonic() - self.t_start, 3),
            }
            records.append({**record, **m})
        return records, bad

    def _progress(self, records: list[dict], dt: float, iter_times: list[float]) -> str:
        """trainer.progress_line of the members' mean, with the population's steps/s."""
        shared = set.intersection(*(set(r) for r in records))
        mean = {n: float(np.mean([r[n] for r in records])) for n in shared}
        mean.update(phase=self.phase.number, env_steps=self.counters["env_steps"])
        mean["train/env_steps_per_s"] = self.size * self.batch / dt
        it = self.counters["iteration"]
        eta = trainer.eta_s(iter_times, self.total_it - it)
        line = trainer.progress_line(it, self.total_it, mean, eta)
        return f"K={self.size} " + line

    def train(self, resume, max_minutes, max_iterations) -> list[trainer.TrainResult]:
        self._start(resume)
        cfg = self.shared
        total = cfg.train.total_steps
        iter_times: list[float] = []
        calls = 0
        stopped_early = False
        while self.counters["env_steps"] < total:
            if max_iterations is not None and calls >= max_iterations:
                stopped_early = True
                break
            if self._out_of_time(max_minutes, iter_times):
                stopped_early = True
                break
            if self.phase.number == 1 and trainer._phase1_done(cfg, self._member_counters(0)):
                # a new phase compiles: stop first if that would overrun the budget (the
                # first iteration of this call, a compile too, is the guess; a call resumed
                # at the switch has timed none, and its budget is whole)
                compile_s = iter_times[0] if iter_times else 0.0
                if self._out_of_time(max_minutes, iter_times, extra_s=compile_s):
                    stopped_early = True
                    break
                self._switch_to_phase2()
            beta = mixing_beta(self.counters["env_steps"], total, cfg.ppo.mix_ramp_fraction)
            t0 = time.monotonic()
            weight = penalty_weight(cfg, self.counters)
            self.ts, self.env_state, metrics = self.phase.epoch_fn(
                self.ts, self.env_state, jnp.float32(beta), jnp.float32(weight)
            )
            metrics = {n: np.asarray(v) for n, v in jax.device_get(metrics).items()}
            dt = time.monotonic() - t0
            iter_times.append(dt)
            calls += 1
            self.counters["iteration"] += 1
            self.counters["env_steps"] += self.batch
            records, bad = self._records(metrics, dt)
            for k, (d, record) in enumerate(zip(self.dirs, records, strict=True)):
                if k not in bad:
                    self.histories[k].append(record)
                    if d is not None:
                        report.append_metrics(d / checkpoint.METRICS, record)
            if bad:
                self._save(final=True, skip=list(bad))
                raise PopulationDiverged("; ".join(bad.values()), sorted(bad), self.resumed_envs)
            self._log(self._progress(records, dt, iter_times))
            it = self.counters["iteration"]
            if it % cfg.train.checkpoint_every == 0:
                last = self.counters["env_steps"] >= total
                self._save(final=last or (max_iterations is not None and calls >= max_iterations))
        it = self.counters["iteration"]
        if self.dirs[0] is not None and (
            it != self.last_ckpt_it
            or not all((d / checkpoint.CHECKPOINT).exists() for d in self.dirs)
            or (cfg.train.save_env_state == "final" and self.last_env_it != it)
            or not all((d / checkpoint.CURVES).exists() for d in self.dirs)
        ):
            self._save(final=True)
        host = jax.device_get(self.ts)
        return [
            trainer.TrainResult(
                training_state=member(host, k),
                counters=self._member_counters(k),
                history=self.histories[k],
                directory=self.dirs[k],
                stopped_early=stopped_early,
                resumed_envs=self.resumed_envs[k],
            )
            for k in range(self.size)
        ]
