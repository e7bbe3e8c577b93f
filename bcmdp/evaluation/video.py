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

from bcmdp.io import WriteError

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


def complete_mp4(path: str | os.PathLike[str]) -> bool:
    """Whether the file is a whole MP4: top-level boxes that fill it exactly, one of them the ``moov``
    index ffmpeg writes last. (ffmpeg, as imageio runs it, leaves a file cut short when the file system
    refuses more data, and imageio does not check its exit status.)"""
    size, at, boxes = os.path.getsize(path), 0, set()
    with open(path, "rb") as fh:
        while at < size:
            fh.seek(at)
            head = fh.read(16)
            if len(head) < 8:
                return False
            length, kind = int.from_bytes(head[:4], "big"), head[4:8]
            if length == 1 and len(head) == 16:
                length = int.from_bytes(head[8:16], "big")
            elif length == 0:
                length = size - at
            if length < 8:
                return False
            boxes.add(kind)
            at += length
    return at == size and b"moov" in boxes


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
    interrupted evaluation leaves no half-written video. ``written`` lists the finished files. A video
    that cannot be written whole (the file system takes no more data, or ffmpeg stopped) is a
    ``bcmdp.io.WriteError`` that names it.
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
                with _writing(path):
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
            writer, _, path, e = self._open[i]
            ok = bool(success[i])
            status = f"step {t}/{self.steps}  success: {'yes' if ok else 'no'}"
            lines = [f"{self.tasks[i]}  episode {e}", status]
            with _writing(path):
                writer.append_data(annotate(frame, lines, ok))

    def finish(self) -> None:
        """The round's episodes ended: close their videos and move them to their names."""
        for i, (writer, tmp, path, _) in list(self._open.items()):
            with _writing(path):
                writer.close()
            del self._open[i]
            if not complete_mp4(tmp):
                size = tmp.stat().st_size
                tmp.unlink(missing_ok=True)
                raise WriteError(
                    f"cannot write {path}: ffmpeg wrote {size:,} bytes of it and stopped, an incomplete MP4 "
                    "(the file system took no more data?): free space there or write the videos elsewhere"
                )
            os.replace(tmp, path)
            self.written.append(path)

    def close(self) -> None:
        """Drop any video still open (an evaluation that failed or was interrupted)."""
        for writer, tmp, _, _ in self._open.values():
            try:
                writer.close()
            except OSError:
                pass  # ffmpeg has stopped already: what stopped it is being raised
            finally:
                tmp.unlink(missing_ok=True)
        self._open.clear()


class _writing:
    """Around a call of the MP4 writer: an ``OSError`` (ffmpeg stopped, its pipe broke) becomes a
    one-line ``WriteError`` naming the video (imageio's own message holds ffmpeg's whole command line)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, err: Any, tb: Any) -> None:
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise WriteError(
                f"cannot write {self.path}: ffmpeg stopped writing it ({first}); check the free space "
                "there, or write the videos elsewhere"
            ) from err
