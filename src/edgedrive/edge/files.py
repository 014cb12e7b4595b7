"""Reading a file the edge is handed (a model, a manifest, its MAC, a key), the one careful way: a
regular file only, checked on the open descriptor before any byte is read. A symbolic link as the
last component, a directory, a device, a FIFO or a socket is refused, and opening cannot block.
Standard library only: this package runs on the Pi."""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Callable

KINDS = {stat.S_IFDIR: "a directory", stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device",
         stat.S_IFIFO: "a FIFO", stat.S_IFSOCK: "a socket"}


class NotRegularFile(OSError):
    """The path is no regular file; ``kind`` says what it is ("a directory", "a FIFO", ...)."""

    def __init__(self, path: str | os.PathLike, kind: str) -> None:
        super().__init__(errno.EINVAL, f"{path} is {kind}")
        self.kind = kind


class FileTooLarge(OSError):
    """Over ``max_bytes``: ``size`` bytes at open, or (``grew``) more than that while read."""

    def __init__(self, path: str | os.PathLike, size: int, max_bytes: int, grew: bool) -> None:
        super().__init__(errno.EFBIG, f"{path} is over {max_bytes} bytes")
        self.size, self.max_bytes, self.grew = size, max_bytes, grew


def is_symlink_refusal(exc: OSError) -> bool:
    """Whether ``os.open(..., O_NOFOLLOW)`` refused the path because it is a symbolic link."""
    return exc.errno == errno.ELOOP


def read_regular_file(path: str | os.PathLike, max_bytes: int,
                      check: Callable[[os.stat_result], None] | None = None) -> bytes:
    """The bytes of ``path``, read once, at most ``max_bytes``. Raises FileNotFoundError, OSError with
    errno ELOOP for a symbolic link (:func:`is_symlink_refusal`), :class:`NotRegularFile`,
    :class:`FileTooLarge`, or whatever ``check`` raises on the file's stat (called before any read)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(path, KINDS.get(stat.S_IFMT(st.st_mode), "not a regular file"))
        if check is not None:
            check(st)
        if st.st_size > max_bytes:
            raise FileTooLarge(path, st.st_size, max_bytes, grew=False)
    except BaseException:
        os.close(fd)
        raise
    with os.fdopen(fd, "rb") as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise FileTooLarge(path, len(data), max_bytes, grew=True)
    return data
