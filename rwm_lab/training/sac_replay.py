"""The SAC trainer's replay: transitions in NumPy arrays, kept on disk as append-only chunks.

The run folder holds `replay/chunk_N.npz` (complete chunks, written once) and each checkpoint's
`replay_tail.npz` (the rest), so a checkpoint costs the new transitions only.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch


class Replay:
    """Transitions in numpy arrays, persisted as append-only chunks plus a tail."""

    FIELDS = ("obs", "action", "reward", "next_obs", "discount")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, chunk: int = 5_000):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.discount = np.zeros(capacity, np.float32)
        self.size, self.chunk, self.chunks_saved = 0, chunk, 0

    def add(self, obs, action, reward: float, next_obs, discount: float) -> None:
        """Append one transition (the buffer holds the whole run: no overwriting)."""
        i = self.size
        if i >= len(self.reward):
            raise ValueError(f"replay is full ({i} transitions); raise its capacity")
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.discount[i] = next_obs, discount
        self.size = i + 1

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[torch.Tensor, ...]:
        """Uniform minibatch: (B, obs), (B, act), (B,), (B, obs), (B,) tensors."""
        idx = rng.integers(0, self.size, batch)
        return tuple(torch.from_numpy(getattr(self, f)[idx]) for f in self.FIELDS)

    def _slice(self, lo: int, hi: int) -> dict[str, np.ndarray]:
        return {f: getattr(self, f)[lo:hi] for f in self.FIELDS}

    def save(self, folder: Path, tail_path: Path) -> None:
        """Write the complete chunks not yet on disk, and the rest to `tail_path`."""
        folder.mkdir(parents=True, exist_ok=True)
        while (self.chunks_saved + 1) * self.chunk <= self.size:
            k = self.chunks_saved
            tmp = folder / f"chunk_{k:05d}.tmp.npz"
            np.savez(tmp, **self._slice(k * self.chunk, (k + 1) * self.chunk))
            os.replace(tmp, folder / f"chunk_{k:05d}.npz")
            self.chunks_saved += 1
        lo = self.chunks_saved * self.chunk
        np.savez(tail_path, size=np.array(self.size), **self._slice(lo, self.size))

    def load(self, folder: Path, tail_path: Path) -> None:
        """Inverse of `save` (chunks beyond the tail's size are ignored)."""
        with np.load(tail_path, allow_pickle=False) as t:
            size = int(t["size"])
            n_chunks = size // self.chunk
            for k in range(n_chunks):
                with np.load(folder / f"chunk_{k:05d}.npz", allow_pickle=False) as c:
                    for f in self.FIELDS:
                        getattr(self, f)[k * self.chunk : (k + 1) * self.chunk] = c[f]
            for f in self.FIELDS:
                getattr(self, f)[n_chunks * self.chunk : size] = t[f]
        self.size, self.chunks_saved = size, n_chunks
