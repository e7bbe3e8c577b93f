"""Videos of evaluation episodes: ``evaluate(..., video_dir=DIR)`` writes ``DIR/<task>-episode<e>.mp4`` for
the first ``video_episodes`` episodes of every task, from the envs' ``rgb_array`` rendering, with the task,
the step and whether the episode has succeeded so far drawn on each frame.

The evaluation loop calls a :class:`VideoRecorder` at three points (an episode round starts, after each
step, the round ends) and nothing else changes: the recorder renders sub-envs that the loop has already
stepped, so the evaluation's numbers are the same with or without videos. Rendering happens in the
process that steps the envs, so videos need a sync vector env (``evaluate`` picks one).

Writing needs the ``video`` extra (``imageio`` with the ``imageio-ffmpeg`` wheel, which ships its own
ffmpeg, and ``pillow`` for the text); Meta-World frames need an OpenGL library for offscreen rendering
(see ``bcmdp.envs.metaworld``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

MIN_SIDE = 240
"""Frames smaller than this (the toy's 96 x 96) are enlarged by a whole factor so the text stays legible."""
EXTRA = "pip install 'bcmdp[video]'"


def video_name(task: str, episode: int) -> str:
    """The file of ``task``'s episode ``episode`` (0-based) in the video folder."""
    return f"{task}-episode{episode}.mp4"


def check_video_dependencies() -> Any:
    """The ``imageio.v2`` module, after checking that the MP4 writer (``imageio-ffmpeg``) and ``pillow``
    are installed; an ``ImportError`` naming the extra otherwise."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the MP4 writer's ffmpeg)
        import PIL  # noqa: F401  (the text on the frames)
    except ImportError as err:
        raise ImportError(f"videos need imageio, imageio-ffmpeg and pillow: {EXTRA} ({err})") from err
    return imageio


def annotate(frame: np.ndarray, lines: list[str], success: bool) -> np.ndarray:
    """``frame`` (``(H, W, 3)`` uint8) enlarged to at least :data:`MIN_SIDE` pixels a side, with ``lines``
    written in a dark band at the top; the band's last line is green once ``success`` is set."""
    from PIL import Image, ImageDraw, ImageFont  # checked by check_video_dependencies

    frame = np.asarray(frame, dtype=np.uint8)
    scale = -(-MIN_SIDE // min(frame.shape[:2]))
    if scale > 1:
        frame = frame.repeat(scale, axis=0).repeat(scale, axis=1)
    h, w = frame.shape[:2]
    size = max(10, min(h, w) // 18)
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image, "RGBA")
    font = ImageFont.load_default(size=size)
    pad = max(2, size // 4)
    draw.rectangle((0, 0, w, pad + len(lines) * (size + pad)), fill=(0, 0, 0, 150))
    for i, line in enumerate(lines):
        last = i == len(lines) - 1
        colour = (90, 230, 90) if last and success else (255, 255, 255)
        draw.text((pad, pad + i * (size + pad)), line, fill=colour, font=font)
    return np.asarray(image)


class VideoRecorder:
    """Records the first ``episodes`` episodes of every task of a per-task vector env into ``video_dir``.

    The evaluation loop calls :meth:`start` after resetting a round of episodes (with each sub-env's
    episode index and whether it counts), :meth:`step` after every step (with the step number and each
    sub-env's success so far) and :meth:`finish` when the round ends; :meth:`close` drops unfinished
    files. Each file is written under a temporary name and renamed when its episode ends, so an
    interrupted evaluation leaves no half-written video. ``written`` lists the finished files.
    """

    def __init__(self, video_dir: str | os.PathLike[str], envs: Any, episodes: int = 1) -> None:
        if int(episodes) < 1:
            raise ValueError(f"video_episodes must be at least 1, got {episodes}")
        self.imageio = check_video_dependencies()
        self.dir = Path(video_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.envs = envs
        self.tasks = tuple(envs.tasks)
        self.episodes = int(episodes)
        self.fps = int((envs.metadata or {}).get("render_fps") or 30)
        self.steps = 0
        self.written: list[Path] = []
        self._open: dict[int, tuple[Any, Path, Path, int]] = {}  # sub-env -> writer, tmp, path, episode

    def _frames(self, index: list[int]) -> list[np.ndarray]:
        subs = getattr(self.envs, "envs", None)  # a sync vector env renders one sub-env at a time
        if subs is not None:
            frames = [subs[i].render() for i in index]
        else:
            every = self.envs.render()
            frames = [every[i] for i in index]
        for i, frame in zip(index, frames):
            if frame is None:
                raise RuntimeError(
                    f"sub-env {i} ({self.tasks[i]}) rendered nothing; videos need envs made with "
                    "render_mode='rgb_array'"
                )
        return frames

    def start(self, episode: np.ndarray, valid: np.ndarray, steps: int) -> None:
        """A round of episodes was reset: open a video for each sub-env whose episode is to be recorded
        and write its first frame (step 0)."""
        self.steps = int(steps)
        for i, (e, counted) in enumerate(zip(np.asarray(episode), np.asarray(valid))):
            if counted and e < self.episodes:
                path = self.dir / video_name(self.tasks[i], int(e))
                tmp = path.with_name(f".{path.stem}.tmp.mp4")
                writer = self.imageio.get_writer(tmp, fps=self.fps, codec="libx264", macro_block_size=2)
                self._open[i] = (writer, tmp, path, int(e))
        self.step(0, np.zeros(len(self.tasks), dtype=bool))

    def step(self, t: int, success: np.ndarray) -> None:
        """Append the frame after step ``t`` of every recorded sub-env (``success``: per sub-env, whether
        its episode has succeeded at any step so far)."""
        if not self._open:
            return
        index = list(self._open)
        for i, frame in zip(index, self._frames(index)):
            writer, _, _, e = self._open[i]
            ok = bool(success[i])
            status = f"step {t}/{self.steps}  success: {'yes' if ok else 'no'}"
            lines = [f"{self.tasks[i]}  episode {e}", status]
            writer.append_data(annotate(frame, lines, ok))

    def finish(self) -> None:
        """The round's episodes ended: close their videos and move them to their names."""
        for writer, tmp, path, _ in self._open.values():
            writer.close()
            os.replace(tmp, path)
            self.written.append(path)
        self._open.clear()

    def close(self) -> None:
        """Drop any video still open (an evaluation that failed or was interrupted)."""
        for writer, tmp, _, _ in self._open.values():
            try:
                writer.close()
            finally:
                tmp.unlink(missing_ok=True)
        self._open.clear()
