"""Per-environment random streams, so that a batch of N reproduces N single environments.

Environment i of a batch seeded `s` draws from its own generator seeded `s + i` (the
convention of Gymnasium's vector environments). Every draw is made per environment and
stacked, so what environment i sees never depends on how many others share its batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class EnvRandom:
    """N independent `numpy.random.Generator`s; every method returns `[len(ids), *shape]`."""

    def __init__(self, seeds: Sequence[int]):
        self.seeds = [int(s) for s in seeds]
        self.generators = [np.random.default_rng(s) for s in self.seeds]

    @classmethod
    def from_seed(cls, seed: int, num_envs: int) -> EnvRandom:
        return cls([seed + i for i in range(num_envs)])

    def __len__(self) -> int:
        return len(self.generators)

    def _gens(self, ids: np.ndarray | slice | None) -> list[np.random.Generator]:
        if ids is None or (isinstance(ids, slice) and ids == slice(None)):
            return self.generators
        if isinstance(ids, slice):
            return self.generators[ids]
        ids = np.asarray(ids)
        if ids.dtype == bool:
            ids = np.flatnonzero(ids)
        return [self.generators[i] for i in ids]

    def standard_normal(self, shape: tuple[int, ...], ids=None) -> np.ndarray:
        return np.stack([g.standard_normal(shape) for g in self._gens(ids)]).reshape(-1, *shape)

    def random(self, shape: tuple[int, ...], ids=None) -> np.ndarray:
        return np.stack([g.random(shape) for g in self._gens(ids)]).reshape(-1, *shape)

    def integers(self, high: int, ids=None) -> np.ndarray:
        """One integer in [0, high) per environment, [len(ids)]."""
        return np.array([g.integers(high) for g in self._gens(ids)], dtype=np.int64)

    def uniform(self, low: float, high: float, ids=None) -> np.ndarray:
        """One float in [low, high) per environment, [len(ids)]."""
        return np.array([g.uniform(low, high) for g in self._gens(ids)])
