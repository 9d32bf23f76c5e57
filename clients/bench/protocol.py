"""Benchmark of the wire protocol: encoding and decoding cost per message, for every kind.

encode: from named values (any client); encode_body (arm kinds): from the body's floats whole, as the
cell's processes send their messages.
"""

from __future__ import annotations

import time

import numpy as np

from service.cooperation.states import Phase, TaskState
from service.wire.protocol import FIELDS, Decoder, Kind, encode, encode_body
from solvers.priority import Priority


def _values(kind: Kind, rng: np.random.Generator) -> dict:
    if kind == Kind.STATUS:
        return {"phase": Phase.MOVE, "priority": Priority.HIC_FIRST, "state": TaskState.RUNNING, "solves": 1,
                "failures": 0, "fallbacks": 0,
                "position_error": 1e-4, "orientation_error": 1e-4, "internal_force_error": 0.1}
    return {name: rng.normal(size=n) if n > 1 else float(rng.normal()) for name, n in FIELDS[kind]}


def bench_protocol(repeats: int = 20000) -> dict:
    """Median and p99 [us] of encode and decode per kind, over `repeats` messages each."""
    rng = np.random.default_rng(0)
    out = {}
    clock = time.perf_counter_ns
    for kind in Kind:
        values = _values(kind, rng)
        decoder = Decoder(kind)
        enc, dec = np.empty(repeats), np.empty(repeats)
        for i in range(repeats):
            t0 = clock()
            data = encode(kind, i, i * 1e-3, arm=0, **values)
            t1 = clock()
            decoder.decode(data)
            t2 = clock()
            enc[i], dec[i] = t1 - t0, t2 - t1
        out[kind.name.lower()] = {
            "bytes": len(data),
            "encode_median_us": float(np.median(enc) / 1e3), "encode_p99_us": float(np.percentile(enc, 99) / 1e3),
            "decode_median_us": float(np.median(dec) / 1e3), "decode_p99_us": float(np.percentile(dec, 99) / 1e3),
        }
        if kind != Kind.STATUS:
            body = decoder.decode(data).body
            for i in range(repeats):
                t0 = clock()
                same = encode_body(kind, repeats - 1, (repeats - 1) * 1e-3, 0, body)
                enc[i] = clock() - t0
            if same != data:
                raise RuntimeError(f"{kind.name}: encode_body and encode wrote different messages")
            out[kind.name.lower()]["encode_body_median_us"] = float(np.median(enc) / 1e3)
    return {"benchmark": "protocol", "repeats": repeats, "kinds": out}
