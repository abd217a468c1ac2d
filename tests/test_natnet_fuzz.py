"""Fuzzing the NatNet decoder: arbitrary and mutated packets of every version raise NatNetError or
decode, never another exception, and never allocate more than the packet justifies.

The suite runs a few thousand cases (seconds); ``python benchmarks/bench_natnet.py --fuzz 100000``
runs the documented longer campaign (10^5 generated and mutated packets) with the same mutator."""

from __future__ import annotations

import contextlib
import struct
import tracemalloc

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from natnet_samples import VERSIONS, packet, sample_frame, sample_modeldef

from dloctl.natnet.fuzz import mutate, seeds
from dloctl.natnet.protocol import NatNetError, decode

SEEDS = seeds() + [packet(n) for n in ("mocapframe_packet", "mocapframe_packet_occluded", "modeldef_packet", "serverinfo_packet")]
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)


def _decode_or_natnet_error(data: bytes, version: tuple[int, int]) -> None:
    with contextlib.suppress(NatNetError):
        decode(data, version)


@FUZZ
@given(st.binary(max_size=600), st.sampled_from(VERSIONS))
def test_arbitrary_bytes(data: bytes, version: tuple[int, int]) -> None:
    _decode_or_natnet_error(data, version)


@FUZZ
@given(st.integers(0, 15).map(lambda i: [7, 5, 0, 1, 3, 12, 13, 14, 2, 8, 4, 6, 9, 10, 11, 100][i]), st.binary(max_size=400),
       st.sampled_from(VERSIONS))
def test_valid_header_arbitrary_payload(mid: int, payload: bytes, version: tuple[int, int]) -> None:
    _decode_or_natnet_error(struct.pack("<HH", mid, len(payload)) + payload, version)


@FUZZ
@given(st.sampled_from(range(len(SEEDS))), st.integers(0, 2**32 - 1), st.sampled_from(VERSIONS))
def test_mutated_packets(which: int, seed: int, version: tuple[int, int]) -> None:
    _decode_or_natnet_error(mutate(SEEDS[which], np.random.default_rng(seed)), version)


def test_mutations_keep_exercising_the_decoder() -> None:
    """The mutator is not trivially rejected at the header: a share of mutants decodes fully."""
    rng = np.random.default_rng(1)
    ok = 0
    for i in range(2000):
        try:
            decode(mutate(SEEDS[i % len(SEEDS)], rng), VERSIONS[i % len(VERSIONS)])
            ok += 1
        except NatNetError:
            pass
    assert 0.02 * 2000 < ok < 0.98 * 2000


def test_memory_is_bounded_by_the_packet() -> None:
    """Peak allocation while decoding a mutant stays within a fixed multiple of its size (no count
    taken at its word: a count of 2^31 must not allocate 2^31 of anything). The bound: decoded
    objects are at most ~50 Python objects per item of >= 5 bytes plus a constant for the numpy views."""
    rng = np.random.default_rng(2)
    frames = [sample_frame(0, labeled=40, bodies=8), sample_modeldef()]
    from dloctl.natnet.protocol import encode

    raws = [encode(m, v) for m in frames for v in VERSIONS]  # type: ignore[arg-type]
    tracemalloc.start()
    try:
        worst = 0.0
        for i in range(300):
            data = mutate(raws[i % len(raws)], rng)
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            with contextlib.suppress(NatNetError):
                decode(data, VERSIONS[i % len(VERSIONS)])
            peak = tracemalloc.get_traced_memory()[1] - base
            worst = max(worst, peak / (len(data) + 1))
    finally:
        tracemalloc.stop()
    assert worst < 400 + 64 * 1024 / 64  # bytes allocated per packet byte (packets here are >= 64 bytes)
