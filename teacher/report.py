"""Metrics log (JSON lines) and training-curve plots."""

import json
import math
import os
from pathlib import Path

CURVE_KEYS = (
    "train/reward",
    "train/episode/return",
    "train/episode/length",
    "train/in_view",
    "train/xy_distance",
    "train/fell",
    "loss/policy",
    "loss/value",
    "loss/kl",
    "loss/explained_variance",
    "train/learning_rate",
    "train/log_std",
    "train/env_steps_per_s",
    "reward/clip_share",
    "train/penalty_weight",
    "eval/return",
    "eval/in_view",
    "eval/falls_per_1000_steps",
    "eval/joint_speed_within_limit",
    # an ROA teacher's: the adapted policy (on z_hat) beside the oracle, and phi against z
    "eval_adapted/return",
    "eval_adapted/in_view",
    "eval_adapted/falls_per_1000_steps",
    "loss/latent_error",
    "loss/latent_spread",
    "train/roa_lambda",
)


def append_metrics(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line (non-finite floats written as null)."""
    clean = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()
    }
    with open(path, "a") as f:
        f.write(json.dumps(clean) + "\n")


def read_metrics(path: str | os.PathLike) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def latent_fit(records: list[dict]) -> dict[str, float]:
    """An ROA run's phi against z over ``records`` (a stretch of its log): the means of phi's
    error |z - z_hat|, z's spread |z - mean z| and lambda, and error / spread (phi reads the
    dynamics beyond z's average below 1)."""

    def mean(key: str) -> float:
        return sum(r[key] for r in records) / len(records)

    error, spread = mean("loss/latent_error"), mean("loss/latent_spread")
    return {"error": error, "spread": spread, "lambda": mean("train/roa_lambda"),
            "ratio": error / spread}  # fmt: skip


def plot_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> None:
    """Plot the CURVE_KEYS present in the log against env steps (one panel each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    keys = [k for k in CURVE_KEYS if any(r.get(k) is not None for r in records)]
    if not records or not keys:
        return
    cols = 3
    rows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.6 * rows), squeeze=False)
    for ax, key in zip(axes.flat, keys, strict=False):
        pts = [(r["env_steps"], r[key]) for r in records if r.get(key) is not None]
        xs, ys = zip(*pts, strict=True)
        ax.plot(xs, ys, lw=1)
        ax.set_title(key, fontsize=9)
        ax.tick_params(labelsize=7)
        phase2 = [r["env_steps"] for r in records if r.get("phase") == 2]
        if phase2 and any(r.get("phase") == 1 for r in records):
            ax.axvline(phase2[0], color="gray", ls="--", lw=0.8)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.tight_layout()
    tmp = Path(png_path).with_name(".curves.tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, png_path)
