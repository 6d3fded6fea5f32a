"""udon-feed (the real entrypoint) for the multi-process tests; SIGTERMs itself when its stdin closes."""

from __future__ import annotations

import threading

from agent_cli import _stop_on_eof

from udon_mesh.cli.feed import entrypoint

if __name__ == "__main__":
    threading.Thread(target=_stop_on_eof, daemon=True).start()
    entrypoint()
