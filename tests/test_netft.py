"""ATI Net F/T RDT over UDP: the codec against the manual's layout, the client against the emulator on loopback.

Layout reference: ATI's Net F/T / Ethernet Axia manuals, "UDP Interface Using RDT" (request
``0x1234, command, sample_count`` as Uint16, Uint16, Uint32; records of Uint32 rdt_sequence, ft_sequence,
status and six Int32 counts, all big-endian). The emulator binds port 0, so each test gets a free port.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

from dloctl.errors import HardwareError
from dloctl.netft import (
    RECORD_SIZE,
    NetFTClient,
    NetFTEmulator,
    NetFTProtocolError,
    RdtCommand,
    RdtRecord,
    decode_records,
    decode_request,
    encode_records,
    encode_request,
)

WRENCH = np.array([1.5, -2.25, 9.81, 0.125, -0.0625, 0.03125])  # [N, N m]
CPF, CPT = 1_000_000.0, 1_000.0  # distinct, so a swapped divisor shows


def test_request_bytes_are_the_manuals_layout() -> None:
    assert encode_request(RdtCommand.START_REALTIME, 0) == bytes.fromhex("1234 0002 00000000")
    assert encode_request(RdtCommand.SET_BIAS, 1000) == bytes.fromhex("1234 0042 000003e8")
    assert decode_request(encode_request(RdtCommand.START_BUFFERED, 7)) == (RdtCommand.START_BUFFERED, 7)
    with pytest.raises(NetFTProtocolError, match="header 0x4321"):
        decode_request(bytes.fromhex("4321 0002 00000000"))
    with pytest.raises(NetFTProtocolError, match="request of 7 bytes"):
        decode_request(bytes(7))
    with pytest.raises(ValueError, match="16 bits"):
        encode_request(0x10000)


def test_records_round_trip_and_match_a_hand_packed_record() -> None:
    rec = RdtRecord(1, 4_000_000_000, 0, (1, -2, 3, -(2**31), 2**31 - 1, 0))
    raw = struct.pack(">III6i", 1, 4_000_000_000, 0, 1, -2, 3, -(2**31), 2**31 - 1, 0)
    assert encode_records([rec]) == raw and len(raw) == RECORD_SIZE == 36
    two = encode_records([rec, RdtRecord(2, 5, 0x80000000, (0,) * 6)])
    assert decode_records(two) == [rec, RdtRecord(2, 5, 0x80000000, (0,) * 6)]  # buffered: several per datagram
    for bad in (b"", raw[:-1], raw + b"\x00"):
        with pytest.raises(NetFTProtocolError, match=f"{len(bad)} bytes is not a whole number of 36-byte"):
            decode_records(bad)
    assert np.allclose(RdtRecord(1, 1, 0, (1_500_000, 0, 0, 125, 0, 0)).wrench(CPF, CPT), [1.5, 0, 0, 0.125, 0, 0])


@pytest.fixture
def emulator() -> Iterator[NetFTEmulator]:
    emu = NetFTEmulator(lambda: WRENCH, counts_per_force=CPF, counts_per_torque=CPT, rate_hz=2000.0, skip=frozenset({3, 4, 9}))
    yield emu
    emu.close()


def _read_until(client: NetFTClient, rdt: int) -> None:
    """Read until the stream passed record ``rdt`` (a guard of 1000 reads, not a timing assertion)."""
    for _ in range(1000):
        if client.read().rdt_sequence >= rdt:
            return
        time.sleep(0.002)
    raise AssertionError(f"the emulator never reached record {rdt}")


def test_client_scales_counts_and_counts_sequence_gaps(emulator: NetFTEmulator) -> None:
    host, port = emulator.address
    client = NetFTClient(host, port, counts_per_force=CPF, counts_per_torque=CPT, timeout_s=2.0)
    client.open()
    try:
        _read_until(client, 12)
        sample = client.read()
        # counts are rounded to integers: the reading is within half a count of the truth
        assert np.allclose(sample.wrench[:3], WRENCH[:3], atol=0.5 / CPF)
        assert np.allclose(sample.wrench[3:], WRENCH[3:], atol=0.5 / CPT)
        assert sample.status == 0
        assert client.lost == 3  # records 3, 4 and 9 were never sent
        assert client.received == sample.rdt_sequence - 3
        assert emulator.requests[0] == (RdtCommand.START_REALTIME, 0)
    finally:
        client.close()
        client.close()  # idempotent
    for _ in range(1000):  # the emulator's thread handles the stop request when it gets to it
        if (RdtCommand.STOP, 0) in emulator.requests:
            break
        time.sleep(0.002)
    assert (RdtCommand.STOP, 0) in emulator.requests


def test_a_malformed_datagram_is_one_typed_error_and_the_stream_goes_on(emulator: NetFTEmulator) -> None:
    host, port = emulator.address
    client = NetFTClient(host, port, counts_per_force=CPF, counts_per_torque=CPT, timeout_s=2.0)
    client.open()
    try:
        _read_until(client, 1)
        emulator.send_raw(b"\x00" * 35)
        with pytest.raises(NetFTProtocolError, match="35 bytes"):
            for _ in range(1000):  # until the injected datagram is drained
                client.read()
                time.sleep(0.002)
        assert client.malformed == 1
        assert isinstance(NetFTProtocolError("x"), HardwareError)  # the loop's fault type
        seq = client.read().rdt_sequence
        _read_until(client, seq + 2)
    finally:
        client.close()


def test_bias_command_zeroes_the_load(emulator: NetFTEmulator) -> None:
    host, port = emulator.address
    client = NetFTClient(host, port, counts_per_force=CPF, counts_per_torque=CPT, timeout_s=2.0)
    client.open()
    try:
        _read_until(client, 1)
        client.command(RdtCommand.SET_BIAS)
        for _ in range(1000):
            if np.allclose(client.read().wrench, 0.0):
                break
            time.sleep(0.002)
        assert np.allclose(client.read().wrench, 0.0)
    finally:
        client.close()


def test_no_sensor_is_a_hardware_error_and_bad_options_are_refused() -> None:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens there now
    client = NetFTClient("127.0.0.1", port, timeout_s=0.2)
    client.open()
    try:
        with pytest.raises(HardwareError, match=f"Net F/T 127.0.0.1:{port}"):
            client.read()
    finally:
        client.close()
    with pytest.raises(HardwareError, match="not open"):
        NetFTClient("127.0.0.1").read()
    with pytest.raises(ValueError, match="counts_per_force must be a finite number > 0, got 0"):
        NetFTClient("127.0.0.1", counts_per_force=0)
    with pytest.raises(ValueError, match="port must be in 1..65535, got 70000"):
        NetFTClient("127.0.0.1", port=70000)
