"""The one seed channel: every random number of a run comes from generators derived here.

From the run seed the protocol derives, at two fixed points, one numpy and one torch
generator: ``run_streams`` at run start (a method's constructor: initial weights) and
``task_streams`` at the start of each task i (``LearnContext.rng`` / ``torch_rng``).  Each
point is ``SeedSequence(seed, spawn_key=(point..., stream))`` with point ``(0,)`` for the run
start and ``(1, i)`` for task i, stream 0 for numpy and 1 for torch, so the streams are
independent of one another and of anything else a process has done before.

Nothing in clbench reads or reseeds process-global random state (torch's default generator,
numpy's legacy global, ``random``).  A library that insists on global seeding (SB3's agents,
robosuite's placement samplers) runs inside ``global_seed``, which saves the three global
states, seeds them, and restores them on the way out.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

_NUMPY, _TORCH = 0, 1


@dataclass(frozen=True)
class Streams:
    """The numpy and torch generators of one point of a run."""

    numpy: np.random.Generator
    torch: torch.Generator


def _streams(seed: int, point: tuple[int, ...]) -> Streams:
    import torch

    def ss(stream: int) -> np.random.SeedSequence:
        return np.random.SeedSequence(seed, spawn_key=(*point, stream))

    torch_seed = int(ss(_TORCH).generate_state(1, np.uint64)[0])
    return Streams(np.random.default_rng(ss(_NUMPY)), torch.Generator().manual_seed(torch_seed))


def run_streams(seed: int) -> Streams:
    """The generators a method is constructed with (run start; the same again on resume)."""
    return _streams(seed, (0,))


def task_streams(seed: int, index: int) -> Streams:
    """The generators of task ``index`` of a run (its ``LearnContext``)."""
    return _streams(seed, (1, index))


def torch_generator(seed: int) -> torch.Generator:
    """A fresh local torch generator (never the global one)."""
    import torch

    return torch.Generator().manual_seed(int(seed))


@contextmanager
def global_seed(seed: int) -> Iterator[None]:
    """Seed the global random states of ``random``, numpy and torch for a library that reads
    them, and restore all three afterwards, so nothing leaks into the rest of the process."""
    import torch

    saved = random.getstate(), torch.random.get_rng_state()
    try:
        random.seed(seed)
        torch.manual_seed(seed)
        with numpy_global_seed(seed):
            yield
    finally:
        random.setstate(saved[0])
        torch.random.set_rng_state(saved[1])


@contextmanager
def numpy_global_seed(seed: int) -> Iterator[None]:
    """``global_seed`` for numpy's legacy global state alone (rliable's bootstrap reads it),
    without importing torch, so that showing a board stays light."""
    saved = np.random.get_state()
    try:
        np.random.seed(seed % 2**32)
        yield
    finally:
        np.random.set_state(saved)


@contextmanager
def deterministic_torch(threads: int = 1) -> Iterator[None]:
    """torch's deterministic kernels on ``threads`` threads inside the block (a run), the
    caller's settings restored after.  ``torch.use_deterministic_algorithms(True)`` would also
    import the compiler (about 1.5 s) only to set its flag; clbench never compiles, so the ATen
    switch alone is set: torch's one private call in clbench, here."""
    import torch

    saved = torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()
    torch.set_num_threads(threads)
    torch._C._set_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch._C._set_deterministic_algorithms(saved[0])
        torch.set_num_threads(saved[1])
