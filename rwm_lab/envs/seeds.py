"""Seeds of every rollout outside the session: episode starts and random streams, stated once.

A run seeded `seed` starts its episode `episode` from `episode_seed(seed, episode, use)` and
draws its noise from `stream(seed, name, index)`. Each `use` and `name` keeps the formula its
trainer has always used, so shipped checkpoints, stored data and quoted numbers stay what they
were (`tests/test_rollout_path.py` pins the formulas):

| use           | reset seed of episode e            | who                                   |
|---------------|------------------------------------|---------------------------------------|
| "training"    | seed * 1_000_003 + e               | train walker / humanoid-walk / dagger |
| "world-model" | seed * 100_003 + e                 | world-model collection                |
| "evaluation"  | seed + 20_000 + e                  | every trainer's evaluations           |

An evaluation environment is built with `evaluation_env_seed(seed)` = seed + 10_000 (the task's
own randomness), so it never shares a stream with the training environment.
"""

from __future__ import annotations

import numpy as np

EPISODE_SEEDS: dict[str, tuple[int, int]] = {
    "training": (1_000_003, 0),
    "world-model": (100_003, 0),
    "evaluation": (1, 20_000),
}
"""use -> (stride, offset): episode e of seed s starts from s * stride + offset + e."""

STREAMS: dict[str, tuple[int | str, ...]] = {
    "collection": (17,),
    "collection-episode": (17, "index"),
    "branches": (47,),
    "split": (23,),
    "fit": (31,),
    "validation": (41,),
    "whitening": (43,),
    "episode-gains": ("index", 3),
}
"""name -> the words after the seed of `numpy.random.default_rng([seed, *words])` ("index":
the episode or item the stream belongs to)."""

EVALUATION_ENV_OFFSET = 10_000
"""An evaluation environment's task seed is the run's seed plus this."""


def episode_seed(seed: int, episode: int, use: str = "training") -> int:
    """The reset seed of episode `episode` of a run seeded `seed` (module table)."""
    try:
        stride, offset = EPISODE_SEEDS[use]
    except KeyError:
        raise ValueError(
            f"episode seeds for {use!r}: unknown; accepted: {', '.join(EPISODE_SEEDS)}"
        ) from None
    return seed * stride + offset + episode


def evaluation_env_seed(seed: int) -> int:
    """The task seed of a run's evaluation environment."""
    return seed + EVALUATION_ENV_OFFSET


def stream(seed: int, name: str, index: int | None = None) -> np.random.Generator:
    """The random stream `name` of a run seeded `seed` (of item `index` where the stream is one
    per episode)."""
    try:
        words = STREAMS[name]
    except KeyError:
        raise ValueError(
            f"random stream {name!r}: unknown; accepted: {', '.join(STREAMS)}"
        ) from None
    if ("index" in words) != (index is not None):
        raise ValueError(f"random stream {name!r}: index {index!r} given or missing wrongly")
    return np.random.default_rng([seed, *(index if w == "index" else w for w in words)])
