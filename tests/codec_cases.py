"""What the codec tests share: ``rejected``, and a small seeded map of agent 1 with map bodies of it forged from
docs/wire-format.md (tests/wire_doc.py)."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
import torch
from wire_doc import envelope, fingerprint, map_body
from wire_doc import frame as doc_frame

from transport.codec import Codec, CodecConfig, MapReceiver, Rejected
from transport.messages import MapMessage

KEY = b"map-codec-test-key-0123456789abcdef"
P, F = 64, 2
N = P * F
EPOCH, OTHER = 1234567, 7654321  # sender epochs of forged messages
SEQ = itertools.count(int(time.time() * 1e6) + 10**12)  # forged frames are sealed after any real codec's (seq orders
# a sender's epochs: a frame of another epoch sealed before the newest applied is stale)


def theta0_of(rows: int = P, features: int = F) -> np.ndarray:
    return np.random.default_rng(1234).uniform(-1e-4, 1e-4, (rows, features)).astype(np.float32)


def initial(theta0: np.ndarray | None = None) -> MapMessage:
    t = theta0_of() if theta0 is None else theta0
    return MapMessage(1, 0, torch.from_numpy(t.copy()), torch.zeros(t.shape, dtype=torch.int32))


INIT = fingerprint(theta0_of())


def body(
    idx=(1, 2, 6),
    values=(0.5, -2.0, 1.0),
    counters=(3, 1, 1),
    *,
    rows=None,
    epoch=EPOCH,
    init=INIT,
    shape=(P, F),
    **kw,
) -> dict:
    """A map body of agent 1's map that changes the entries ``idx`` (default: three f32 entries): a message lists
    whole rows, so the other entries of those rows go with the initial map's value and counter 0. ``rows``: the
    listed rows exactly as given (forged ones too), ``values`` and ``counters`` then for all their entries."""
    if rows is not None:
        return map_body(rows, values, counters, epoch=epoch, init=init, shape=shape, **kw)
    idx = np.asarray(idx, np.int64)
    features, coding = shape[1], kw.get("coding", "f32")
    rows = np.unique(idx // features)
    entries = (rows[:, None] * features + np.arange(features)).reshape(-1)
    at = {int(e): i for i, e in enumerate(idx.tolist())}
    t0 = theta0_of().reshape(-1)

    def fill(e: int) -> float:  # the initial map in the body's coding (forged entries beyond the map: 0)
        return float(t0[e]) if coding == "f32" and 0 <= e < t0.size else 0.0

    vals = [values[at[e]] if e in at else fill(e) for e in entries.tolist()]
    cnts = [counters[at[e]] if e in at else 0 for e in entries.tolist()]
    return map_body(rows, vals, cnts, epoch=epoch, init=init, shape=shape, **kw)


def change(**fields) -> dict:
    """The default body with some of its fields replaced."""
    return {**body(), **fields}


def frame(
    b: dict,
    version: int,
    kind: str = "map",
    sender: int = 1,
    to: int | None | str = "default",
    signer: int | None = None,
) -> bytes:
    """A frame of ``sender`` (signed by ``signer``, default the sender) for agent 2 (``to``)."""
    return doc_frame(envelope(kind, b, sender=sender, to=to, version=version, seq=next(SEQ)), KEY, signer)


def same_bits(a, b) -> bool:
    a, b = (np.asarray(x.numpy() if isinstance(x, torch.Tensor) else x, np.float32).reshape(-1) for x in (a, b))
    return np.array_equal(a.view(np.uint32), b.view(np.uint32))


def rejected(reason: str, fn, *args, **kwargs) -> None:
    with pytest.raises(Rejected) as info:
        fn(*args, **kwargs)
    assert info.value.reason_code == reason, str(info.value)


def receiver(cfg: CodecConfig = CodecConfig(), init: MapMessage | None = None, agent: int = 2) -> MapReceiver:
    return MapReceiver(Codec(cfg, KEY, agent), init or initial())


def state(r: MapReceiver) -> tuple:
    """Everything a receiver holds: its life and, per sender, epoch, version, versions applied and the replica."""
    st = r.state_dict()
    return st["life"], {
        s: (
            d["epoch"],
            d["version"],
            d["applied"],
            r.replica(s).theta.numpy().tobytes(),
            r.replica(s).counters.numpy().tobytes(),
        )
        for s, d in st["replicas"].items()
    }


def message(version: int, theta: np.ndarray, counters: np.ndarray, shape=(P, F)) -> MapMessage:
    return MapMessage(
        1,
        version,
        torch.from_numpy(np.array(theta, np.float32).reshape(shape)),
        torch.from_numpy(np.array(counters, np.int32).reshape(shape)),
    )
