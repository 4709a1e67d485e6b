"""Who owns the cores: torch's intra-op threads beside MuJoCo's C threads.

While ``mujoco.batch`` steps the physics on its own threads, torch's OpenMP workers are
idle, but after each parallel torch region they *spin* for a while before they sleep,
on the very cores the physics needs. Between two physics chunks the env (and the trot
controller of the legged team, 17 times per control step) runs small torch ops, so
with torch on its default thread count the workers spin through most of the physics.
Measured on the 2-core machine (300 envs, MuJoCo on 2 threads, one env step): the Go2
team 270 ms with torch on 2 threads against 168 ms on one, the physics itself 218
against 142 ms of it. So the env steps torch on one thread, the Trainer collects on
one, and only the update, where torch does the heavy work, gets them all.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch

__all__ = ["torch_threads"]


@contextmanager
def torch_threads(n: int):
    """Run the block with torch on ``n`` intra-op threads, then restore the count.

    ``torch.set_num_threads`` is process-wide and cheap (under a microsecond), so the
    count can change around every env step.

    Examples:
        >>> before = torch.get_num_threads()
        >>> with torch_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
        >>> with torch_threads(0):
        ...     pass
        Traceback (most recent call last):
        ...
        ValueError: n must be an integer >= 1, got 0
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
