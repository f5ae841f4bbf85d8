"""Entry points of the worker processes unn starts (process pools, Ray tasks).

A worker sets its own torch thread count, as the CLI does for its process; the library functions
they run leave their caller's setting alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def set_threads(threads: int) -> None:
    """``threads`` torch threads in this process (intra-op: the networks' arithmetic)."""
    import torch

    torch.set_num_threads(threads)


def single_threaded() -> None:
    """One torch thread in this process: parallelism comes from running workers side by side."""
    set_threads(1)


def in_worker(function: Callable[..., Any], *args: Any) -> Any:
    """``function(*args)`` in a fresh worker (a Ray task's entry point), single-threaded first."""
    single_threaded()
    return function(*args)
