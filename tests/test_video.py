"""Offscreen videos: a short mp4 reads back with the right frame count; the script's errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

import pentapede
from pentapede.camera import video

ROOT = Path(__file__).resolve().parents[1]


def test_video_reads_back(tmp_path):
    # tests/test_student.py's env (its student video compiled this one-env step already)
    env = pentapede.make_env(obstacles=False, moving_ball=False)
    path = tmp_path / "clip.mp4"
    frames = video.write_video(
        env, lambda obs: jnp.zeros((1, 18)), str(path), seconds=0.2, width=160, height=120
    )
    assert frames == 10  # 0.2 s at 50 Hz
    cap = cv2.VideoCapture(str(path))
    read = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        read.append(frame)
    cap.release()
    assert len(read) == frames
    assert read[0].shape == (120, 160, 3)
    assert np.std(read[0]) > 1.0


def test_compose_frame_places_inset_and_text():
    main = np.zeros((120, 160, 3), np.uint8)
    inset = np.full((40, 40, 3), (255, 0, 0), np.uint8)  # red in RGB
    frame = video.compose_frame(main, inset, ["alpha 1"])
    assert frame.shape == (120, 160, 3)
    assert tuple(frame[20, 160 - 8 - 20]) == (0, 0, 255)  # red in BGR, top-right corner
    assert frame[:40, :60].max() == 255  # the text


def _script(*args):
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "eval_video.py"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


def test_script_help_and_missing_checkpoint(tmp_path):
    shown = _script("--help")
    assert shown.returncode == 0 and "--seconds" in shown.stdout
    bad = _script(str(tmp_path / "no_run"), "--out", str(tmp_path / "x.mp4"))
    assert bad.returncode == 1
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "no_run" in lines[0], bad.stderr
    assert not (tmp_path / "x.mp4").exists()
