"""Recordings of real sensors as RGB-D datasets: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and RealSense
SDK files, read with the optional ``rosbags`` package (``pip install "lsw[ros]"``); see
docs/recordings.md.

``is_recording(path)`` says whether a path is one (by name and layout, without rosbags); damaged
recordings (cut short, without their index or metadata.yaml) give the messages before the damage
(:mod:`lsw.io.recordings.bag`);
``open_recording(path, stride=1, max_frames=None, input=None)`` opens it
(:class:`lsw.io.recordings.dataset.RecordingDataset`; ``input``: an ``lsw.config.InputConfig``, a
dict of its recording keys, or None for the defaults).
"""
from __future__ import annotations

from pathlib import Path

RECORDING_SUFFIXES = (".bag", ".mcap", ".db3")


def is_recording(path) -> bool:
    """A ``.bag`` / ``.mcap`` / ``.db3`` file, or a ROS 2 bag folder (``metadata.yaml`` naming
    ``rosbag2_bagfile_information``, or — its metadata.yaml lost — a folder holding ``.db3`` / ``.mcap``
    files and no metadata.yaml)."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in RECORDING_SUFFIXES
    if not p.is_dir():
        return False
    meta = p / "metadata.yaml"
    if meta.is_file():
        with meta.open("rb") as f:
            return b"rosbag2_bagfile_information" in f.read(4096)
    return any(q.suffix in (".db3", ".mcap") and q.is_file() for q in p.iterdir())


def open_recording(path, stride=1, max_frames=None, input=None, **options):
    """Open a recording as a RecordingDataset (see the module doc)."""
    from lsw.io.recordings.dataset import RecordingDataset
    return RecordingDataset(path, stride=stride, max_frames=max_frames, input=input, **options)


__all__ = ["is_recording", "open_recording", "RECORDING_SUFFIXES"]
