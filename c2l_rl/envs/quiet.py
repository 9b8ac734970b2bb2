"""Silencing what native simulators print on their own file descriptors.

pybullet writes ``pybullet build time: ...`` to stderr when imported and ``argv[0]=`` to stdout each time a
client connects, from C, so Python's ``contextlib.redirect_stdout`` cannot catch it. :func:`native_output_silenced`
points the process's file descriptors 1 and 2 at ``/dev/null`` for the duration of a block, after flushing both
Python's and C's buffers, and restores them afterwards, also on an exception (whose traceback prints later).

Examples:
    >>> import os
    >>> from c2l_rl.envs.quiet import native_output_silenced
    >>> with native_output_silenced():
    ...     _ = os.write(1, b"printed by native code\\n")
    >>> print("visible")
    visible
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

__all__ = ["native_output_silenced"]

_LIBC = ctypes.CDLL(None)


def _flush_all() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, ValueError):  # a closed or replaced stream
            pass
    _LIBC.fflush(None)


@contextlib.contextmanager
def native_output_silenced(enabled: bool = True) -> Iterator[None]:
    """Sends file descriptors 1 and 2 to ``/dev/null`` inside the block (a no-op with ``enabled=False``).

    Where the descriptors cannot be duplicated (an embedded interpreter without them), the block runs unsilenced.
    """
    if not enabled:
        yield
        return
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:
        yield
        return
    _flush_all()
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        _flush_all()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
