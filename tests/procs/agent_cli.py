"""udon-agent (the real entrypoint) for the multi-process tests; SIGTERMs itself when its stdin closes.

tests/procs/harness.Children closes a child's stdin when the test ends or dies, so a daemon started through this
script stops cleanly (checkpoint, exit 0) instead of lingering.
"""

from __future__ import annotations

import os
import signal
import threading

from udon_mesh.cli.agent import entrypoint


def _stop_on_eof() -> None:
    try:
        while os.read(0, 1024):
            pass
    except OSError:
        pass
    os.kill(os.getpid(), signal.SIGTERM)


if __name__ == "__main__":
    threading.Thread(target=_stop_on_eof, daemon=True).start()
    entrypoint()
