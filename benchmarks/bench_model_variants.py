"""MJX speed of Pentapede model variants, built by ``mujoco.MjSpec`` edits of the shipped model.

Each variant sets the few things it varies explicitly (shank geometry, which tree pairs
exist, HFE/KFE limits, Newton iterations), so the script gives the same variants whatever
``assets/pentapede.xml`` currently ships. For each variant it prints:

- ``ncon`` and ``nefc`` of ``mjx.make_data`` (MJX's fixed sizes: every candidate contact and
  every limit row is computed each step, touching or not);
- MJX: the jitted, vmapped physics time per env-step (``ctrl_dt / timestep`` = 4 substeps)
  at ``--num-envs`` N, median over ``--repeats`` timed calls of ``--steps`` env-steps each.
  Calls of all variants are interleaved round by round (the order rotates each round), so
  load from other jobs hits them alike. One compile per variant;
- C MuJoCo: single-thread physics steps/s, holding the home pose with MuJoCo's own position
  servos of the motors' kp, kd and torque limit (``servo_model``), interleaved likewise;
- MJX runs the env's motor law (``pentapede.actuators``) before every substep;
- stands?: env 0 of the batch holds the ``home`` targets for ``--stand-seconds`` (10 s) and must
  keep its base height (within 4 cm), position (2 cm), uprightness and joint angles, as in
  ``tests/test_model.py``. Envs 1..N-1 get home + noise (``--sigma`` x the env's action scale,
  redrawn every env-step), which keeps the solver busy (MJX's Newton loop stops early once
  converged, so a batch of identical, resting robots would time too fast). Most of them fall
  over under this noise; the shares still finite, and finite with the base above 0.3 m, are
  printed as a stability hint.

The device is whatever jax picks (CPU here, the GPU on a GPU host):

  python benchmarks/bench_model_variants.py                       # N = 256, variants a-e
  python benchmarks/bench_model_variants.py --num-envs 8192 --json variants_gpu.json
  python benchmarks/bench_model_variants.py --variants c d f --num-envs 1024
"""

from __future__ import annotations

import copy
import json
import math
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pentapede import actuators, cli
from pentapede import model as pm
from pentapede.env import ARM_SCALE, LEG_SCALE
from pentapede.quiet_mjx import mjx

PROG = "bench_model_variants.py"

CTRL_DT = 0.02  # s, the env's policy period
# The shank capsule as it was before the lean tree contacts (commit 8947c9c): from the knee
# end down to 0.28 m below the shank body, radius 0.025; the foot sphere below it had pairs.
OLD_SHANK_BOTTOM_Z = -0.28
OLD_SHANK_RADIUS = 0.025
MENAGERIE_HFE_KFE_RANGE = 9.42478  # +-3 pi, never reached
PITCH_JOINTS = tuple(f"{leg}_{j}" for leg in pm.LEGS for j in ("HFE", "KFE"))

# name -> (description, settings)
VARIANTS = {
    "a": (
        "before: feet + shanks + base vs trees",
        dict(lean=False, limits=True, iterations=2, trees=True),
    ),
    "b": ("lean tree contacts", dict(lean=True, limits=True, iterations=2, trees=True)),
    "c": ("b, no HFE/KFE limits", dict(lean=True, limits=False, iterations=2, trees=True)),
    "d": ("c, Newton 1 iteration", dict(lean=True, limits=False, iterations=1, trees=True)),
    "e": ("a without trees", dict(lean=False, limits=True, iterations=2, trees=False)),
    "f": ("d without trees", dict(lean=True, limits=False, iterations=1, trees=False)),
    "g": ("c without trees", dict(lean=True, limits=False, iterations=2, trees=False)),
    "h": (
        "c, trees vs a base capsule, not the box",
        dict(lean=True, limits=False, iterations=2, trees=True, base_capsule=True),
    ),
}
VARIANTS["i"] = ("h, the floor meets the feet only", {**VARIANTS["h"][1], "floor_feet_only": True})
VARIANTS["j"] = (
    "i, trees vs base + front shanks only",
    {**VARIANTS["i"][1], "front_shanks_only": True},
)


def build_variant(
    lean: bool,
    limits: bool,
    iterations: int,
    trees: bool,
    base_capsule: bool = False,
    floor_feet_only: bool = False,
    front_shanks_only: bool = False,
) -> mujoco.MjModel:
    """The shipped model with these settings applied (each one set, whatever the XML has)."""
    spec = mujoco.MjSpec.from_file(str(pm.MODEL_PATH))

    # Shanks: lean = the capsule runs down to the foot centre with the foot's radius, so it
    # contains the foot sphere and a tree touching the foot touches the shank.
    for leg in pm.LEGS:
        shank, foot = spec.geom(f"{leg}_shank"), spec.geom(f"{leg}_foot")
        top = np.array(shank.fromto[:3])
        if not np.isfinite(top).all():
            raise ValueError(f"{leg}_shank must be given by fromto in pentapede.xml")
        bottom_z = foot.pos[2] if lean else OLD_SHANK_BOTTOM_Z
        shank.fromto = [*top, top[0], top[1], bottom_z]
        shank.size = [foot.size[0] if lean else OLD_SHANK_RADIUS, 0, 0]

    # Tree pairs: rebuilt from the first one's contact parameters.
    tree_pairs = [p for p in spec.pairs if p.name.startswith("tree_")]
    t = tree_pairs[0]
    params = dict(
        condim=t.condim,
        solref=list(t.solref),
        solimp=list(t.solimp),
        friction=list(t.friction),
        margin=t.margin,
        gap=t.gap,
    )
    for p in tree_pairs:
        spec.delete(p)
    # The floor against the base box and the thighs (frictionless, like the tree pairs):
    # contacts that only ever end an episode. Feet only = the env finds falls from the
    # geoms' poses instead (pentapede.env), and MJX has 12 fewer contact rows.
    for p in [p for p in spec.pairs if p.name.startswith(f"{pm.FLOOR_GEOM}/")]:
        if p.geomname2 not in pm.FOOT_GEOMS:
            spec.delete(p)
    if not floor_feet_only:
        for g in (pm.BASE_GEOM, *pm.THIGH_GEOMS):
            spec.add_pair(
                name=f"{pm.FLOOR_GEOM}/{g}", geomname1=pm.FLOOR_GEOM, geomname2=g, **params
            )
    # The base against the trees: its box (MJX's general convex collider for capsule-box)
    # or a capsule along x around it (capsule-capsule, closed form).
    proxy = pm.BASE_TREE_GEOM
    if base_capsule and not any(g.name == proxy for g in spec.geoms):
        box = spec.geom(pm.BASE_GEOM)
        half_x, radius = box.size[0] - box.size[1], box.size[1]
        spec.body("base").add_geom(
            name=proxy,
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[-half_x, 0, 0, half_x, 0, 0],
            size=[radius, 0, 0],
            contype=0,
            conaffinity=0,
            density=0,
            group=3,
            rgba=[0, 0, 0, 0],
        )
    base = proxy if base_capsule else pm.BASE_GEOM
    if trees:
        shanks = pm.SHANK_GEOMS[:2] if front_shanks_only else pm.SHANK_GEOMS  # LF, RF first
        robot = [base, *shanks] + ([] if lean else [*pm.FOOT_GEOMS])
        for tree in pm.TREE_BODIES:
            for g in robot:
                spec.add_pair(name=f"{tree}/{g}", geomname1=tree, geomname2=g, **params)

    # HFE/KFE: Menagerie's +-3 pi limits (the motors' targets are clipped to a joint's
    # range), or none and the env's target range (pentapede.actuators).
    for name in PITCH_JOINTS:
        joint = spec.joint(name)
        if limits:
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.range = [-MENAGERIE_HFE_KFE_RANGE, MENAGERIE_HFE_KFE_RANGE]
        else:
            joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE

    spec.option.iterations = iterations
    return spec.compile()


def _strong(tree):
    """Strip weak types so the jitted rollout fed its own output compiles only once."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


def home_data(m: mujoco.MjModel) -> mujoco.MjData:
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(pm.HOME_KEY).id)
    mujoco.mj_forward(m, d)
    return d


def servo_model(m: mujoco.MjModel) -> mujoco.MjModel:
    """A copy whose motors are MuJoCo position servos with the motors' kp, kd and limit (no
    speed clamp), holding ``home`` through ctrl: C MuJoCo runs its own PD loop, so its
    steps/s are not a Python loop's."""
    servo = copy.deepcopy(m)
    motors = actuators.from_model(m)
    servo.actuator_gainprm[:, 0] = motors.kp
    servo.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    servo.actuator_biasprm[:, :3] = np.stack([0 * motors.kp, -motors.kp, -motors.kd], 1)
    servo.actuator_ctrlrange[:] = np.stack([motors.target_low, motors.target_high], 1)
    servo.actuator_forcelimited[:] = 1
    servo.actuator_forcerange[:] = np.stack([-motors.limit, motors.limit], 1)
    return servo


class MjxVariant:
    """One variant's batch, its jitted rollout of ``steps`` env-steps and its timings."""

    def __init__(self, m: mujoco.MjModel, num_envs: int, steps: int, sigma: float):
        self.m, self.n, self.steps = m, num_envs, steps
        substeps = int(round(CTRL_DT / m.opt.timestep))
        mx = mjx.put_model(m)
        d = home_data(m)
        self.qpos0 = d.qpos.copy()
        dx = _strong(mjx.put_data(m, d))
        sizes = mjx.make_data(m)._impl
        self.ncon, self.nefc = int(sizes.contact.dist.shape[0]), int(sizes.efc_J.shape[0])
        self.state = jax.tree.map(
            lambda x: jnp.array(jnp.broadcast_to(x, (num_envs, *x.shape))), dx
        )
        home = jnp.asarray(pm.home_targets(m), jnp.float32)
        motors = actuators.from_model(m)
        scale = sigma * jnp.asarray((LEG_SCALE,) * 12 + ARM_SCALE, jnp.float32)
        noise_mask = jnp.ones((num_envs, 1), jnp.float32).at[0].set(0.0)  # env 0: exact home

        def substep(d, targets):  # the env's motor law, then the physics
            torque, _ = actuators.pd_torque(motors, targets, d.qpos[7:25], d.qvel[6:24])
            return mjx.step(mx, d.replace(ctrl=torque))  # mx closed over, not a jit argument

        step = jax.vmap(substep)

        @jax.jit
        def run(state, key):
            def body(state, k):
                targets = home + jax.random.normal(k, (num_envs, m.nu)) * scale * noise_mask
                state = jax.lax.fori_loop(0, substeps, lambda _, s: step(s, targets), state)
                return state, state.qpos[0, 2]

            return jax.lax.scan(body, state, jax.random.split(key, steps))

        self.lowered = run.lower(self.state, jax.random.PRNGKey(0))
        self.run = None  # set by compile(): one compile per variant, no retracing
        self.calls = 0
        self.times: list[float] = []
        self.min_height = float(self.qpos0[2])
        self.compile_s = float("nan")

    def compile(self):
        t0 = time.perf_counter()
        self.run = self.lowered.compile()
        self.compile_s = time.perf_counter() - t0
        return self

    def call(self, timed: bool):
        key = jax.random.PRNGKey(self.calls)  # the same noise sequence for every variant
        t0 = time.perf_counter()
        self.state, heights = self.run(self.state, key)
        jax.block_until_ready(self.state.qpos)
        dt = time.perf_counter() - t0
        if timed:
            self.times.append(dt)
        self.min_height = min(self.min_height, float(np.asarray(heights).min()))
        self.calls += 1

    def us_per_env_step(self) -> float:
        return statistics.median(self.times) / (self.n * self.steps) * 1e6

    def stand(self) -> tuple[bool, str]:
        """The home-ctrl env (0) against tests/test_model.py's stand criteria."""
        q0, q = self.qpos0, np.asarray(self.state.qpos[0], np.float64)
        if not np.isfinite(q).all():
            return False, "non-finite"
        w, x, y, z = q[3:7] / np.linalg.norm(q[3:7])
        up = 1 - 2 * (x * x + y * y)
        drift = np.linalg.norm(q[:2] - q0[:2])
        joints = np.abs(q[7:] - q0[7:]).max()
        ok = (
            abs(q[2] - q0[2]) < 0.04
            and self.min_height > q0[2] - 0.05
            and drift < 0.02
            and up > 0.995
            and joints < 0.15
        )
        detail = f"z {q[2]:.3f} m (min {self.min_height:.3f}), up {up:.4f}, "
        return ok, detail + f"xy drift {drift * 100:.1f} cm, joints {joints:.3f} rad"

    def noisy_shares(self) -> tuple[float, float]:
        """Envs 1..N-1 (noisy ctrl): share finite, share finite with the base above 0.3 m."""
        q = np.asarray(self.state.qpos[1:])
        if len(q) == 0:
            return float("nan"), float("nan")
        finite = np.isfinite(q).all(axis=1)
        return float(finite.mean()), float((finite & (q[:, 2] > 0.3)).mean())


def c_mujoco_rates(models: dict, rounds: int, seconds: float) -> dict:
    """Single-thread C MuJoCo physics steps/s per variant, interleaved rounds, medians."""
    models = {k: servo_model(m) for k, m in models.items()}
    datas = {k: home_data(m) for k, m in models.items()}
    for k, m in models.items():
        datas[k].ctrl[:] = pm.home_targets(m)
    rates = {k: [] for k in models}
    keys = list(models)
    for r in range(rounds):
        for k in keys[r % len(keys) :] + keys[: r % len(keys)]:
            m, d = models[k], datas[k]
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                for _ in range(500):
                    mujoco.mj_step(m, d)
                n += 500
            rates[k].append(n / (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in rates.items()}


def main(argv=None) -> int:
    parser = cli.Parser(__doc__, prog=PROG)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=50, help="env-steps per jitted call")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per variant (min)")
    parser.add_argument("--stand-seconds", type=float, default=10.0)
    parser.add_argument("--sigma", type=float, default=0.3, help="ctrl noise, action units")
    parser.add_argument("--variants", nargs="+", default=list("abcde"), choices=list(VARIANTS))
    parser.add_argument("--c-seconds", type=float, default=1.0, help="C MuJoCo time per round")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    for name in ("num_envs", "steps", "repeats"):
        value = getattr(args, name)
        parser.need(value >= 1, f"--{name.replace('_', '-')} must be >= 1, got {value}")
    for name in ("stand_seconds", "c_seconds"):
        value = getattr(args, name)
        parser.need(value > 0, f"--{name.replace('_', '-')} must be > 0 s, got {value}")
    parser.need(args.sigma >= 0, f"--sigma must be >= 0, got {args.sigma}")
    parser.need_output(args.json, "--json")

    device = jax.devices()[0]
    print(
        f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
        f"mujoco {mujoco.__version__}, N = {args.num_envs}, {args.steps} env-steps per call",
        flush=True,
    )
    models = {k: build_variant(**VARIANTS[k][1]) for k in args.variants}
    runs = {}
    for k, m in models.items():
        runs[k] = MjxVariant(m, args.num_envs, args.steps, args.sigma)
        print(
            f"  ({k}) {VARIANTS[k][0]:38s} npair {m.npair:3d}  ncon {runs[k].ncon:3d}  "
            f"nefc {runs[k].nefc:3d}",
            flush=True,
        )

    # Trace and lower one by one (Python), compile side by side (XLA releases the GIL).
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=len(runs)) as pool:
        list(pool.map(MjxVariant.compile, runs.values()))
    print(
        f"  compiled in {time.perf_counter() - t0:.0f} s: "
        + ", ".join(f"({k}) {r.compile_s:.0f} s" for k, r in runs.items()),
        flush=True,
    )

    # Calls: 2 untimed warm-ups, then timed ones, until the stand time is covered.
    stand_calls = math.ceil(args.stand_seconds / CTRL_DT / args.steps)
    total_calls = max(2 + args.repeats, stand_calls)
    keys = list(runs)
    t0 = time.perf_counter()
    for c in range(total_calls):
        for k in keys[c % len(keys) :] + keys[: c % len(keys)]:
            runs[k].call(timed=c >= 2)
        print(f"  round {c + 1}/{total_calls} done, {time.perf_counter() - t0:.0f} s", flush=True)
    simulated = total_calls * args.steps * CTRL_DT

    c_rates = c_mujoco_rates(models, rounds=5, seconds=args.c_seconds)

    print(
        f"\n{'variant':44s} {'ncon':>4s} {'nefc':>4s} {'us/env-step':>11s} {'C steps/s':>10s}"
        f"  stands {simulated:.0f} s? (env 0; noisy envs: finite, base > 0.3 m)"
    )
    rows = []
    for k in keys:
        r = runs[k]
        ok, detail = r.stand()
        us = r.us_per_env_step()
        finite, up = r.noisy_shares()
        spread = [t / (r.n * r.steps) * 1e6 for t in r.times]
        print(
            f"({k}) {VARIANTS[k][0]:40s} {r.ncon:4d} {r.nefc:4d} {us:11.1f} {c_rates[k]:10,.0f}"
            f"  {'yes' if ok else 'NO '} ({detail}; {finite:.0%}, {up:.0%})"
        )
        rows.append(
            dict(
                variant=k,
                description=VARIANTS[k][0],
                settings=VARIANTS[k][1],
                npair=int(r.m.npair),
                ncon=r.ncon,
                nefc=r.nefc,
                us_per_env_step=us,
                us_per_env_step_all=spread,
                compile_s=r.compile_s,
                c_mujoco_steps_per_s=c_rates[k],
                stands=bool(ok),
                stand_detail=detail,
                noisy_finite_share=finite,
                noisy_upright_share=up,
            )
        )
    if args.json:
        with open(args.json, "w") as f:
            meta = dict(
                device=device.device_kind,
                backend=jax.default_backend(),
                num_envs=args.num_envs,
                steps=args.steps,
                simulated_s=simulated,
            )
            json.dump({**meta, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
