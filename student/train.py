"""Distil the teacher into the vision student: behaviour cloning, then DAgger rounds.

``distill`` checks everything that can fail (``student.distill_inputs``: dataset, network,
teacher, a student to start from) before the long training, then runs behaviour cloning
(``student.training``) and DAgger rounds (``student.dagger``: the backend of
``DaggerConfig.backend``, chosen here) on the samples (``student.samples``), with a
checkpoint after behaviour cloning and after each round (``Run``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pentapede.atomic_files import atomic_write
from pentapede.env import config_dict
from student import dataset as dataset_lib
from student import networks, policy
from student.ball_labels import LABELS
from student.configs import DaggerConfig, TrainConfig
from student.dagger.common import Backend, load_prior_rounds, run_rounds
from student.distill_inputs import DistillError, DistillInputs, check_inputs
from student.samples import Samples, split_episodes
from student.training import Trainer

__all__ = ["DaggerConfig", "DistillError", "Run", "TrainConfig", "distill", "resume_distill"]


def _checkpoint_config(
    inputs: DistillInputs, train_cfg, dagger_cfg, dataset_dir, init_from
) -> dict:
    """What a checkpoint's config records of the run (before its DAgger data and counters)."""
    net_cfg, data = inputs.net_cfg, inputs.data
    return {
        "network": net_cfg.to_dict(),
        "train": dataclasses.asdict(train_cfg),
        "dagger": dataclasses.asdict(dagger_cfg),
        "obs_size": {"state": net_cfg.state_size},
        "image_shape": list(net_cfg.image_shape),
        "env_overrides": inputs.env_overrides,
        "env_config": config_dict(inputs.env),
        "teacher": inputs.teacher_info,
        # JAX's float32 matmul precision of its episodes: its dataset's, the teacher's
        "matmul_precision": dataset_lib.matmul_precision(inputs.manifest),
        "dataset": {
            "path": str(dataset_dir),
            "frames": int(len(data["state"])),
            "shards": [s["sha256"] for s in inputs.manifest.get("shards", [])],
        },
        "init_from": str(init_from) if init_from is not None else None,
        "renderer": _renderer(dagger_cfg, inputs.initial),
        "labels": dict(LABELS),  # what its ball head was taught (in_picture, ball error)
    }


def _renderer(dagger_cfg, initial) -> str:
    """What draws the student's frames (``policy.RENDERERS``), the frames of its last DAgger
    rounds: what it is run and filmed with."""
    if dagger_cfg.rounds:
        return "raycam" if dagger_cfg.backend == "device" else "gl"
    return initial.renderer if initial is not None else "gl"


@dataclasses.dataclass
class Run:
    """One distillation's state: the samples and their train / val rows, the trainer,
    the DAgger rounds trained on and the counters; ``save`` writes the checkpoint."""

    out: Path
    samples: Samples
    train_rows: np.ndarray
    val_rows: np.ndarray
    trainer: Trainer | None
    normalizer: dict  # the state normaliser saved with the params
    checkpoint_config: dict  # the saved config, less the fields below
    dagger_data: list[dict]  # DAgger rounds trained on: {"path", "sha256", "frames"}
    counters: dict
    last_round: int = 0  # the number of the run's last DAgger round
    last: dict = dataclasses.field(default_factory=dict)
    next_round: int = 1  # the round a resume would start with
    deadline: float | None = None  # time.monotonic() after which no DAgger round starts
    longest_round: float = 0.0  # s, the longest round so far: what the next one may take

    def out_of_time(self, r: int) -> bool:
        """Whether round ``r`` would end past the deadline (then it is left for a resume,
        and a line says so)."""
        if self.deadline is None or time.monotonic() + self.longest_round <= self.deadline:
            return False
        self.trainer.log(
            {"phase": "stop", "next_round": r},
            f"stopping before DAgger round {r}: the time given is spent (a round takes "
            f"{self.longest_round:.0f} s); go on with --resume {self.out}",
        )
        return True

    def timed(self, seconds: float) -> None:
        self.longest_round = max(self.longest_round, seconds)

    def aggregate(self, arrays: dict[str, np.ndarray]) -> None:
        """DAgger frames join the samples, all for training."""
        self.train_rows = np.concatenate([self.train_rows, self.samples.add(arrays)])

    def fit(self, steps: int, phase: str) -> dict:
        self.last = self.trainer.fit(self.samples, self.train_rows, self.val_rows, steps, phase)
        return self.last

    def save(self, last: dict, next_round: int) -> None:
        """The checkpoint, with what `distill(resume=True)` goes on from: the next round, the
        optimiser state and keys (``training``)."""
        self.last, self.next_round = last, next_round
        self.counters["gradient_steps"] = self.trainer.steps_done
        config = {
            **self.checkpoint_config,
            "dagger_data": self.dagger_data,
            "counters": dict(self.counters),
            "last_metrics": last,
            "resume": {"next_round": next_round, "last_round": self.last_round},
        }
        training = self.trainer.training_state()
        policy.save_checkpoint(self.out, self.trainer.params, self.normalizer, config, training)


def distill(
    dataset_dir: str | Path,
    out_dir: str | Path,
    network_overrides: dict | None = None,
    train_cfg: TrainConfig | None = None,
    dagger_cfg: DaggerConfig | None = None,
    teacher_dir: str | Path | None = None,
    log_fn: Callable[[str], None] | None = print,
    renderer=None,
    init_from: str | Path | None = None,
    resume: bool = False,
    max_minutes: float | None = None,
) -> dict:
    """Behaviour cloning on ``dataset_dir``, then ``dagger_cfg.rounds`` DAgger rounds with the
    teacher in ``teacher_dir``; checkpoints in ``out_dir`` after BC and each round.

    ``init_from``: a student directory whose params and state normaliser this run starts
    from (its network must be this one), e.g. to go on with DAgger rounds in a later
    chunk (``bc_steps=0``): its DAgger rounds are aggregated again
    (``student.dagger.common.prior_dagger_rounds``) and the new rounds are numbered on
    from them (beta schedule, episode ids); the optimiser starts afresh.

    ``resume``: go on with the run saved in ``out_dir`` (stopped or killed) from its last
    checkpoint, as `resume_distill` does: its DAgger rounds, optimiser state, keys and
    metrics.jsonl lines are taken up, so the rounds left run as they would have.

    ``max_minutes``: no DAgger round starts that would end (at the longest round's pace)
    more than this after the call began; the run is saved after its last round, and a
    resume goes on from there (chunked GPU runs).

    Raises ``student.dataset.DatasetError`` (missing / empty / corrupt dataset) or
    ``DistillError`` / ``teacher.CheckpointError`` (teacher missing, mismatched).
    Returns a summary dict (final metrics, counters).
    """
    start = time.monotonic()
    train_cfg = train_cfg or TrainConfig()
    dagger_cfg = dagger_cfg or DaggerConfig()
    out = Path(out_dir)
    if resume and init_from is not None:
        raise DistillError("resume goes on from the student in out_dir; leave init_from out")
    inputs = check_inputs(
        dataset_dir, network_overrides, dagger_cfg, teacher_dir, init_from, out if resume else None
    )
    data, net_cfg, initial = inputs.data, inputs.net_cfg, inputs.initial
    saved = _resume_state(initial, out) if resume else None
    if saved is not None:
        init_from = initial.config.get("init_from")

    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / policy.METRICS
    if saved is None:
        metrics_path.write_text("")
    else:  # lines logged after the checkpoint (by a killed run) are logged again below
        lines = metrics_path.read_text().splitlines() if metrics_path.is_file() else []
        records = int(saved["training"]["records"])
        atomic_write(metrics_path, "".join(line + "\n" for line in lines[:records]).encode())
    samples = Samples(data, net_cfg.frame_stack)
    train_rows, val_rows = split_episodes(data["episode"], train_cfg.val_fraction, train_cfg.seed)
    normalizer = (
        initial.normalizer if initial else networks.make_normalizer(data["state"][train_rows])
    )
    run = Run(
        out=out,
        samples=samples,
        train_rows=train_rows,
        val_rows=val_rows,
        trainer=None,
        normalizer=normalizer,
        checkpoint_config=_checkpoint_config(inputs, train_cfg, dagger_cfg, dataset_dir, init_from),
        dagger_data=[],
        counters={"bc_steps": 0, "dagger_rounds": 0, "dagger_frames": 0, "gradient_steps": 0},
        deadline=None if max_minutes is None else start + 60.0 * max_minutes,
    )
    prior_rounds = 0
    if initial is not None:
        run.dagger_data, prior_rounds, arrays = load_prior_rounds(initial, inputs.manifest, log_fn)
        if arrays is not None:
            run.aggregate(arrays)
            del arrays
    run.trainer = trainer = Trainer(net_cfg, train_cfg, normalizer, log_fn, metrics_path)
    if saved is not None:
        trainer.restore(initial.params, saved["training"], str(out))
    elif initial is not None:
        trainer.params = jax.tree.map(jnp.asarray, initial.params)
    if log_fn:
        log_fn(
            f"distill: {len(samples)} frames ({len(run.train_rows)} train, {len(val_rows)} val) "
            f"from {dataset_dir}; network:\n{networks.describe(net_cfg, trainer.params)}"
        )

    first, run.last_round = prior_rounds + 1, prior_rounds + dagger_cfg.rounds
    if saved is None:
        last = run.fit(train_cfg.bc_steps, "bc") if train_cfg.bc_steps else {}
        run.counters["bc_steps"] = train_cfg.bc_steps
        run.save(last, first)
    else:
        run.counters.update(saved["counters"])
        first, run.last_round = saved["next_round"], saved["last_round"]
        run.next_round = first
        run.last = last = dict(initial.config.get("last_metrics", {}))
        if log_fn:
            todo = f"DAgger rounds {first}..{run.last_round} to go"
            log_fn(
                f"resuming {out}: {todo if first <= run.last_round else 'nothing to do'} "
                f"({run.counters['dagger_rounds']} done, {trainer.steps_done} gradient steps)"
            )

    if first <= run.last_round:
        rounds = run.last_round - first + 1
        backend = _dagger_backend(run, dagger_cfg, inputs, rounds, renderer)
        try:
            last = run_rounds(run, dagger_cfg, backend, first, run.last_round, train_cfg.seed)
        finally:
            backend.close()
    return {
        "counters": dict(run.counters),
        "last_metrics": last,
        "out_dir": str(out),
        "finished": run.next_round > run.last_round,  # False: stopped by max_minutes
    }


def _dagger_backend(
    run: Run, cfg: DaggerConfig, inputs: DistillInputs, rounds: int, renderer
) -> Backend:
    """The DAgger backend of ``cfg.backend`` for the next ``rounds`` rounds: the one place a
    backend is chosen. ``renderer`` (a GL renderer to draw with) serves the host's only: the
    device ray-casts its own frames."""
    teacher_fn = inputs.teacher_policy.policy_fn
    precision = dataset_lib.matmul_precision(inputs.manifest)  # the teacher's physics
    if cfg.backend == "device":
        from student.dagger.device import DeviceBackend

        return DeviceBackend(run, cfg, inputs.env, teacher_fn, rounds, precision)
    from student.dagger.host import HostBackend

    return HostBackend(run, cfg, inputs.env, teacher_fn, renderer, precision)


def _resume_state(student: policy.StudentPolicy, out: Path) -> dict:
    """What `distill(resume=True)` takes up from the student saved in ``out``."""
    training = policy.load_training(out)
    plan = student.config.get("resume")
    if training is None or plan is None:
        raise DistillError(
            f"{out}: its student was saved without its training state (by an older version), "
            "so it cannot be resumed; go on from it with --init-from instead"
        )
    return {**plan, "training": training, "counters": dict(student.config["counters"])}


def resume_distill(
    out_dir: str | Path,
    log_fn: Callable[[str], None] | None = print,
    renderer=None,
    workers: int | None = None,
    max_minutes: float | None = None,
) -> dict:
    """Go on with the distillation saved in ``out_dir`` after a stop or a kill, with the
    dataset, teacher and settings of its config.json (``workers`` and ``max_minutes`` may
    change)."""
    config = policy.load_student(out_dir).config
    dagger = dict(config["dagger"], **({} if workers is None else {"workers": workers}))
    return distill(
        config["dataset"]["path"],
        out_dir,
        network_overrides=config["network"],
        # a run saved before shift_labels existed trained on its labels as drawn
        train_cfg=TrainConfig(**{"shift_labels": False, **config["train"]}),
        dagger_cfg=DaggerConfig(**dagger),
        teacher_dir=config["teacher"].get("path") if dagger["rounds"] else None,
        log_fn=log_fn,
        renderer=renderer,
        resume=True,
        max_minutes=max_minutes,
    )
