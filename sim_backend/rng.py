"""Simulator randomness keyed by (seed, stream, step, frame).

A frame's random numbers depend only on its key, never on how many draws came before, so a
resumed run reproduces exactly the frames an uninterrupted run would have taken.
"""

from __future__ import annotations

import zlib

import numpy as np


def stream_key(stream: str) -> int:
    """Stable 32-bit key of a stream name (crc32 of its UTF-8 bytes; same on every platform)."""
    return zlib.crc32(stream.encode("utf-8"))


def frame_rng(seed: int, step: int, frame: int, stream: str = "camera") -> np.random.Generator:
    """Generator keyed by (seed, stream, step, frame) through `numpy.random.SeedSequence`."""
    for name, value in (("seed", seed), ("step", step), ("frame", frame)):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    entropy = [int(seed), stream_key(stream), int(step), int(frame)]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))
