"""Guest processes end with the stage that started them: a stage killed outright (``kill -9``, the
out-of-memory killer, a CI runner's timeout) leaves no emulated Pi running on under PID 1.

:func:`bound_to_caller` prefixes a command with util-linux's ``setpriv --pdeathsig KILL``: the kernel's
parent-death signal, set before ``setpriv`` execs the command and kept across every exec of the
wrappers behind it (unshare, chroot, env, setarch, qemu). The kernel sends it when the *thread* that
started the process ends, so start a guest from a thread that outlives it (the blocking
``subprocess.run`` always does; a ``Popen`` kept by a context manager in the stage's own thread does).
One window is left: a parent killed after the fork and before ``setpriv`` has set the signal (the prctl
call) leaves that child unsignalled; it is the instant between two system calls, and the tests wait for
the child's exec before they kill its parent.
Pure: it builds a command line and runs nothing.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence

SETPRIV = "setpriv"  # util-linux, an essential Debian package (setarch, beside it, times the guests)


class LifetimeError(RuntimeError):
    """The parent-death signal cannot be set on this host."""


def bound_to_caller(cmd: Sequence[str], setpriv: str = SETPRIV) -> list[str]:
    """``cmd`` run so that it is killed (SIGKILL) when the thread that starts it ends."""
    path = shutil.which(setpriv)
    if path is None:
        raise LifetimeError(f"{setpriv} (util-linux) is not on PATH: guest processes could outlive a killed "
                            "stage; install util-linux")
    return [path, "--pdeathsig", "KILL", "--", *cmd]
