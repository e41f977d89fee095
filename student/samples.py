"""Training samples in host memory: stacked frames, the episode split, DAgger's additions.

Frames are stored singly; a ``frame_stack`` k > 1 gathers, per sample, the rows of the
same episode ``stride, 2 stride, ...`` control steps earlier (the dataset's
``render_every``), repeating an episode's first frame where there is no earlier one:
what ``policy.FrameStacker`` does at run time.
"""

from __future__ import annotations

import numpy as np

from student import dataset as dataset_lib


def stack_index(episode: np.ndarray, step: np.ndarray, frame_stack: int) -> np.ndarray:
    """Row indices [N, k] of each sample's stacked frames, oldest first, current last.

    The previous frame of a row is the row of the same episode with the next-lower
    step; an episode's first row is its own previous frame.
    """
    n = len(episode)
    order = np.lexsort((step, episode))
    prev = np.arange(n)
    same = episode[order[1:]] == episode[order[:-1]]
    prev[order[1:][same]] = order[:-1][same]
    idx = np.empty((n, frame_stack), np.int64)
    idx[:, -1] = np.arange(n)
    for j in range(frame_stack - 2, -1, -1):
        idx[:, j] = prev[idx[:, j + 1]]
    return idx


def gather_images(images: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``images`` [N, H, W, 3] at ``index`` [B, k] -> [B, H, W, 3k] (frames along channels)."""
    stacked = images[index]  # [B, k, H, W, 3]
    b, k, h, w, c = stacked.shape
    return np.ascontiguousarray(np.moveaxis(stacked, 1, 3).reshape(b, h, w, k * c))


class Samples:
    """Training samples in host memory, growing by DAgger rounds; minibatches on demand."""

    def __init__(self, arrays: dict[str, np.ndarray], frame_stack: int):
        self.frame_stack = frame_stack
        self.arrays = {k: np.asarray(arrays[k]) for k in dataset_lib.SHARD_FIELDS}
        self._reindex()

    def _reindex(self):
        a = self.arrays
        self.index = stack_index(a["episode"], a["step"], self.frame_stack)

    def __len__(self) -> int:
        return len(self.arrays["state"])

    def add(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """Append ``arrays`` (shard fields); return the new rows' indices."""
        start = len(self)
        self.arrays = {k: np.concatenate([self.arrays[k], arrays[k]]) for k in self.arrays}
        self._reindex()
        return np.arange(start, len(self))

    def batch(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        a = self.arrays
        return {
            "images": gather_images(a["images"], self.index[rows]),
            "ball_mask": a["ball_mask"][rows],  # of the newest frame: the labels' picture
            "state": a["state"][rows],
            "ball": a["ball"][rows],
            "action": a["action"][rows],
        }


def split_episodes(
    episode: np.ndarray, fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (train, val): whole episodes go to validation, ``fraction`` of them."""
    rows = np.arange(len(episode))
    ids = np.unique(episode)
    n_val = int(round(fraction * len(ids)))
    if fraction <= 0 or n_val == 0 or n_val >= len(ids):
        return rows, rows[:0]
    val_ids = np.random.default_rng(seed).choice(ids, n_val, replace=False)
    val = np.isin(episode, val_ids)
    return rows[~val], rows[val]
