"""The training settings of the learned proposer (light: the CLI reads their defaults)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrainConfig:
    """How the proposer is trained (see the module docstring)."""

    steps: int = 3000
    minutes: float = 0.0  # wall-clock budget: > 0 ends the schedule (and the run) when it is spent
    batch: int = 8
    crop: tuple[int, int] = (224, 320)  # H, W: multiples of 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    cache: int = 1200  # samples held as features
    warm_cache: int = 96  # samples drawn before the first step
    new_per_step: int = 1  # samples drawn into the cache per step
    copy_paste: float = 0.5  # probability that a sample gets objects pasted from other images
    zoom: tuple[float, float] = (0.95, 2.0)
    val_every: int = 10  # every val_every-th dataset is the validation split
    val_images: int = 40
    validate_every: int = 500
    checkpoint_every: int = 100
    loaded_images: int = 3000  # decoded training images kept in memory
    rescan_every: int = 200  # steps between looks for newly rendered datasets
    seed: int = 0
    threads: int = 1
