"""What a distillation checks before its long training (``student.train.distill``): the
dataset and the network that fits it, the teacher that labelled it (for DAgger rounds),
the student to start from; what cannot be used is refused in one line (``DistillError``,
``student.dataset.DatasetError``, ``teacher.CheckpointError``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from student import dataset as dataset_lib
from student import networks, policy


class DistillError(RuntimeError):
    """A dataset or teacher that cannot be used for distillation (one-line message)."""


def check_teacher(manifest: dict, teacher_sha256: str, teacher_path: str) -> None:
    """Refuse a teacher other than the one that labelled the dataset."""
    saved = manifest.get("teacher", {}).get("sha256", "")
    if saved and saved != teacher_sha256:
        raise DistillError(
            f"teacher {teacher_path} (sha256 {teacher_sha256[:12]}...) is not the one that "
            f"labelled the dataset (sha256 {saved[:12]}..., {manifest['teacher'].get('path', '?')})"
        )


def network_for_dataset(manifest: dict, **overrides) -> networks.NetworkConfig:
    """The network config with the dataset's image size and frame spacing (plus overrides)."""
    h, w, c = manifest["image_shape"]
    if c != 3:
        raise DistillError(f"dataset images have {c} channels, the student reads RGB (3)")
    stride = int(manifest.get("config", {}).get("collect", {}).get("render_every", 1))
    base = {"image_height": int(h), "image_width": int(w), "frame_stride": stride}
    for k in ("image_height", "image_width"):
        if k in overrides and overrides[k] != base[k]:
            raise DistillError(
                f"network.{k}={overrides[k]} but the dataset's images are {h}x{w}; "
                "collect at the size the student should see"
            )
    return networks.NetworkConfig(**{**base, **overrides})


@dataclasses.dataclass
class DistillInputs:
    """What ``distill`` checked before training: the dataset and its network, the env,
    the teacher (for DAgger) and the student to start from."""

    manifest: dict
    data: dict[str, np.ndarray]
    net_cfg: networks.NetworkConfig
    env_overrides: dict
    env: object
    teacher_policy: object | None
    teacher_info: dict
    initial: policy.StudentPolicy | None


def check_inputs(
    dataset_dir, network_overrides, dagger_cfg, teacher_dir, init_from, resume_dir=None
) -> DistillInputs:
    """Load and check everything that can fail, before the (long) training. The student to
    start from is ``init_from``'s, or ``resume_dir``'s when a run is resumed."""
    manifest = dataset_lib.read_manifest(dataset_dir)
    if sum(s.get("count", 0) for s in manifest.get("shards", [])) == 0:
        raise dataset_lib.DatasetError(f"{dataset_dir}: the dataset is empty (no finished shards)")
    if "image_shape" not in manifest:
        raise dataset_lib.DatasetError(f"{dataset_dir}: the manifest has no image_shape")
    net_cfg = network_for_dataset(manifest, **(network_overrides or {}))
    env_overrides = dict(manifest.get("config", {}).get("env_overrides", {}))

    teacher_policy = env = None
    teacher_info = dict(manifest.get("teacher", {}))
    if dagger_cfg.rounds > 0:
        if teacher_dir is None:
            raise DistillError("DAgger rounds need the teacher (--teacher DIR)")
        import teacher as teacher_lib
        from student.collect import checkpoint_hash

        teacher_policy = teacher_lib.load_policy(teacher_dir)  # first: it names a wrong kind
        digest = checkpoint_hash(teacher_dir)
        check_teacher(manifest, digest, str(teacher_dir))
        env = teacher_policy.make_env(**env_overrides)
        teacher_policy.check_env(env)
        teacher_info = {"path": str(teacher_dir), "sha256": digest}
    start_from = resume_dir if resume_dir is not None else init_from
    initial = policy.load_student(start_from) if start_from is not None else None
    differing = initial.network.differences(net_cfg) if initial is not None else []
    if differing:
        saved, this = initial.network.to_dict(), net_cfg.to_dict()
        raise DistillError(
            f"{'--resume' if resume_dir is not None else '--init-from'} {start_from}: its "
            "network is not this run's: "
            + ", ".join(f"{k} {saved[k]} (this run: {this[k]})" for k in differing)
            + "; drop the network overrides that differ, or train a new student"
        )
    data = dataset_lib.load_dataset(dataset_dir)
    if env is None:
        import pentapede

        env = pentapede.make_env(**env_overrides)
    if data["state"].shape[1] != net_cfg.state_size:
        raise DistillError(
            f"dataset obs['state'] has {data['state'].shape[1]} values, the student "
            f"{net_cfg.state_size}"
        )
    return DistillInputs(
        manifest, data, net_cfg, env_overrides, env, teacher_policy, teacher_info, initial
    )
