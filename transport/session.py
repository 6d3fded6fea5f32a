"""Zenoh sessions of this project's processes: opening one with errors that say what to change, closing
quietly, Zenoh's own log, and the fast exit of a daemon whose state is already on disk.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable

import zenoh

from transport.config import TransportConfig, short_zenoh_error
from udon_common.errors import UdonError

# Zenoh's TCP links close with SO_LINGER = 10 s (compiled in): closing the link of a peer whose radio went down,
# with bytes still unsent, holds the closing thread in the kernel for those 10 s. Zenoh closes links on its RX
# runtime, whose default 2 worker threads both blocked on one departure (it closes two), so no other peer's
# messages were read for 10 s, and sometimes one of them on its net runtime (2 workers), which then stopped the
# other links for ~6 s (docs/network.md, "Departures"). 16 RX and 8 net workers keep the other links served while
# peers leave; idle ones cost nothing. A ZENOH_RUNTIME already in the environment is left as it is (Zenoh reads it
# once, when the process's first session opens).
ZENOH_RUNTIME = "(rx: (worker_threads: 16), net: (worker_threads: 8))"


class TransportError(UdonError):
    """The Zenoh session cannot be opened or used (endpoint in use, bad address, closed session)."""


def open_session(
    cfg: TransportConfig, *, timestamping: bool = False, max_message_bytes: int | None = None
) -> zenoh.Session:
    """A Zenoh session on ``cfg``'s endpoints (``timestamping``: samples get HLC timestamps, which a publisher with
    a cache needs; ``max_message_bytes``: the longest message Zenoh reassembles); TransportError saying what to
    change when it cannot open."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    conf = cfg.zenoh_config_object(max_message_bytes=max_message_bytes)
    if timestamping:
        conf.insert_json5("timestamping/enabled", "true")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as err:
        raise TransportError(open_error(cfg, err)) from None


def open_error(cfg: TransportConfig, err: Exception) -> str:
    text = short_zenoh_error(err)
    endpoints = ", ".join(cfg.listen) or "the default listen endpoint"
    if "Address already in use" in str(err) or "address already in use" in str(err).lower():
        match = re.search(r"bound to (\S+?):?\s*\[", str(err))
        where = match.group(1) if match else endpoints
        return (
            f"cannot listen on {where}: the port is already in use (is another agent with this endpoint "
            "running?); stop it or pass another --listen, e.g. --listen tcp/127.0.0.1:0 for any free port"
        )
    if "invalid socket address" in str(err) or "Can not create a new TCP listener" in str(err):
        return (
            f"cannot open a Zenoh session on listen={list(cfg.listen)} connect={list(cfg.connect)}: {text}; "
            "write endpoints as tcp/<ip>:<port>, e.g. tcp/127.0.0.1:7447 (use an IP address, not a host name)"
        )
    return (
        f"cannot open the Zenoh session (listen={list(cfg.listen)}, connect={list(cfg.connect)}): {text}; "
        "check the endpoints and transport.zenoh_config"
    )


def quietly(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001 - closing: ZError (already undeclared, session gone, close timed out) or
        pass  # RuntimeError "Already borrowed" (another thread is inside a call on it); nothing left to do either way


def finish_process(code: int) -> None:
    """End this process now with exit status ``code``, stdio flushed, skipping the interpreter's shutdown.

    For a daemon whose state is on disk by then (udon-agent: final checkpoint, logs). The shutdown does nothing for
    it and is slow: 3.1-3.6 s of module teardown after the last line of an agent (torch and Zenoh loaded; measured on
    2 busy cores), and with a Zenoh session still closing (ZenohBus.close returned False: a peer's link was down)
    it would abort on that thread (exit status 134, measured)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def enable_zenoh_log(level: str = "error") -> None:
    """Zenoh's own log lines on stderr at ``level`` (RUST_LOG overrides), e.g. a transport it closes."""
    zenoh.init_log_from_env_or(level)
