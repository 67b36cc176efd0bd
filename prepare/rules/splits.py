"""Which train videos are held out as a validation split: by a stable hash of the video id, so that no piece of
a held-out video is trained on, and the trainer (``train.holdout``) and the exports hold out the same videos."""

from __future__ import annotations

import hashlib


def held_out(video: str, share: float) -> bool:
    """Whether a train video belongs to the validation split: its id's sha256, as a number in [0, 1), is below
    ``share``."""
    return int.from_bytes(hashlib.sha256(video.encode()).digest()[:8], "big") / 2 ** 64 < share
