"""Exec a command with ``PR_SET_PDEATHSIG`` set: the launcher's wrapper for each node process.

Run as a script, never imported by a node: ``python -I -S parent_death.py PARENT_PID SIGNAL
EXECUTABLE ARGV0 [ARG ...]``. It

1. gives the process the default SIGINT disposition (a launcher started with SIGINT ignored, by
   ``nohup`` or ``cmd &`` in a script, would otherwise hand that to its nodes, and a SIGINT sent
   before rclpy installs its handler would be lost);
2. asks the kernel (``prctl(PR_SET_PDEATHSIG)``, Linux) to send ``SIGNAL`` when the parent dies,
   and exits with status 1 if the parent ``PARENT_PID`` is already gone (the signal would then
   never come);
3. replaces itself (``execv``) with ``EXECUTABLE``: same PID, same environment, and the death signal
   is kept across the ``exec``.

This is what a ``preexec_fn`` used to do in the forked child; but Python code between ``fork`` and
``exec`` of a multi-threaded launcher is unsafe (CPython's at-fork hooks once raised "release
unlocked lock" there), and without ``preexec_fn`` :class:`subprocess.Popen` forks in C only. The
wrapper costs one interpreter start without ``site`` (a few ms) per node start. It imports only
the standard library, so that it stays fast and cannot fail on the package's own imports.
"""

from __future__ import annotations

import os
import signal
import sys

_PR_SET_PDEATHSIG = 1
EXIT_PARENT_GONE = 1
EXIT_CANNOT_EXEC = 127


def _set_death_signal(sig: int) -> None:
    """``prctl(PR_SET_PDEATHSIG, sig)`` where the C library has it; nothing elsewhere."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes  # here: the wrapper on another platform needs no ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # libc, already loaded by the interpreter
    except (OSError, AttributeError):
        return
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)


def main(argv: list[str]) -> int:
    if len(argv) < 4:
        sys.stderr.write("usage: parent_death.py PARENT_PID SIGNAL EXECUTABLE ARGV0 [ARG ...]\n")
        return 2
    parent_pid, sig, executable, args = int(argv[0]), int(argv[1]), argv[2], argv[3:]
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    _set_death_signal(sig)
    if os.getppid() != parent_pid:
        return EXIT_PARENT_GONE
    try:
        os.execv(executable, args)
    except OSError as exc:
        sys.stderr.write(f"error: could not start {executable}: {exc.strerror or exc}\n")
    return EXIT_CANNOT_EXEC


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
