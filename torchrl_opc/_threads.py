"""The torch thread count of the package's own step-by-step loops."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

#: Torch threads while a collector steps its envs. The loops are many small ops
#: (a policy call and TensorDict bookkeeping per env step), which extra threads
#: only slow down: on a busy 2-core machine two threads made a 5,000-policy
#: mountain_car collection 5-15x slower (``benchmarks/bench_threads.py``).
LOOP_THREADS = 1


@contextlib.contextmanager
def loop_threads() -> Iterator[None]:
    """Run the body with :data:`LOOP_THREADS` torch threads, then restore the caller's count."""
    before = torch.get_num_threads()
    torch.set_num_threads(LOOP_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)
