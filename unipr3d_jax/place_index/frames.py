"""The frames of a place index build or query (a folder's images, or a video's frames written as JPEGs) and the
items made of them."""

from __future__ import annotations

from pathlib import Path

from unipr3d_jax.data.records import DatasetError
from unipr3d_jax.data.sequences import anchor_first
from unipr3d_jax.data.vg_format import IMAGE_SUFFIXES
from unipr3d_jax.locations import absolute, atomic_write, is_bucket

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv")


def list_frames(source: Path, frames_dir: Path, video_stride: int = 10, write: bool = True) -> list[Path]:
    """Images of a folder (sorted by name) or every `video_stride`-th frame of a video, written as JPEGs (with
    `write`; without, only named: another process writes them)."""
    import cv2

    if source.is_dir():
        frames = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    elif source.suffix.lower() in VIDEO_SUFFIXES:
        if is_bucket(source):
            raise DatasetError(f"{source}: a video is read from a local file; copy it out of the bucket first")
        capture = cv2.VideoCapture(str(source))
        if not capture.isOpened():
            raise DatasetError(f"{source}: cannot open the video")
        if write:
            frames_dir.mkdir(parents=True, exist_ok=True)
        frames, number = [], 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            if number % video_stride == 0:
                frames.append(frames_dir / f"{source.stem}_{number:07d}.jpg")
                if write:
                    _write_if_changed(frames[-1], cv2.imencode(".jpg", frame)[1].tobytes())
            number += 1
    else:
        raise DatasetError(f"{source}: expected a folder of images or a video ({'/'.join(VIDEO_SUFFIXES)})")
    if not frames:
        raise DatasetError(f"{source}: no images found")
    return [absolute(f) for f in frames]


def _write_if_changed(path: Path, encoded: bytes) -> None:
    """Writes a frame's JPEG unless the same bytes are there: a rebuild from the video keeps the files' identity
    (size and modification time), which decides whether an interrupted build is continued (`pending`)."""
    if path.is_file() and path.stat().st_size == len(encoded) and path.read_bytes() == encoded:
        return
    atomic_write(path, lambda f: f.write(encoded))


def make_items(frames: list[Path], sequence_length: int) -> list[list[str]]:
    if sequence_length == 1:
        return [[str(f)] for f in frames]
    if len(frames) < sequence_length:
        raise DatasetError(f"{len(frames)} frames cannot make a sequence of {sequence_length}")
    return [[str(p) for p in anchor_first(frames[i:i + sequence_length])]
            for i in range(len(frames) - sequence_length + 1)]
