"""Scoped single-threaded BLAS / OpenMP for the rover's many small model fits.

The rover classifiers fit and evaluate many small problems (a few thousand rows, a handful of
features); with OpenBLAS threads each call pays thread start-up and contention, which on a busy 2-core
machine made a Gaussian mixture fit about 20 times slower than single-threaded (measured).
:func:`single_threaded` limits the thread pools only for the duration of the decorated call
(``threadpoolctl``, restored afterwards), so nothing global is changed.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)


def single_threaded(fn: F) -> F:
    """Run ``fn`` with BLAS and OpenMP thread pools limited to one thread."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
