"""A terminal window for a test: a pseudo-terminal its child runs in, and can close."""

from __future__ import annotations

import contextlib
import fcntl
import os
import subprocess
import termios
from typing import Any


class Terminal:
    """A pseudo-terminal that a child runs in as its session's controlling terminal, as in a
    terminal window: `hang_up` closes the window (the kernel hangs the terminal up and sends its
    session leader, the child, SIGHUP; every later write of the child there fails with EIO)."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        os.set_blocking(self.master, False)
        self.output = bytearray()

    def popen(self, cmd: list[str], **kwargs: Any) -> subprocess.Popen[bytes]:
        def take_terminal() -> None:  # the child, a session leader now: the pty becomes its terminal
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        try:
            return subprocess.Popen(cmd, stdin=self._slave, stdout=self._slave, stderr=self._slave,
                                    start_new_session=True, preexec_fn=take_terminal, **kwargs)
        finally:
            os.close(self._slave)  # the child's only: the hang-up is then the master's close alone

    def drain(self) -> str:
        """Read what the child wrote so far (a full pty buffer would block the child's writes)."""
        with contextlib.suppress(BlockingIOError, OSError):
            while chunk := os.read(self.master, 65536):
                self.output += chunk
        return self.output.decode(errors="replace")

    def hang_up(self) -> None:
        if self.master >= 0:
            self.drain()
            os.close(self.master)
            self.master = -1

