"""Byte layouts of wire protocol version 1 (``firmware_protocol/PROTOCOL.md`` is normative).

Everything here is pure layout: constants, sample packing, and the encoders the
sim firmware emulator and the golden-vector generator use. Decoding a stream
(sequence logic, resynchronisation, counters) is :class:`tactedge.wire.decoder.Decoder`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError, ProtocolError
from tactedge.geometry import SensorGeometry
from tactedge.wire.crc import crc32

PROTOCOL_VERSION = 1
TEST_VID = 0x1209  # pid.codes open VID
TEST_PID = 0x0001  # pid.codes "Test PID"; a product ships with its own VID:PID
REPORT_FRAMES = 0x01
REPORT_INFO = 0x02
REPORT_COMMAND = 0x03
REPORT_STATUS = 0x04
HID_REPORT_BYTES = 64  # full-speed interrupt endpoint, report ID included
MAX_REPORT_BYTES = 16384
SYNC = b"\xa5\x5a"

# report_id, version, flags, format, frame_count, reserved, taxels, boot_id, period_us, seq, t_us
HEADER = struct.Struct("<BBBBBBHHHII")
CRC = struct.Struct("<I")
BULK_PREFIX = struct.Struct("<2sHH")  # sync, length, length ^ 0xFFFF
OVERHEAD = HEADER.size + CRC.size
INFO = struct.Struct("<BBBBIBBBBHBBBB16s")
COMMAND = struct.Struct("<BBBBI")
STATUS = struct.Struct("<BBBBI")
REPORT_INFO_BYTES = INFO.size + CRC.size
REPORT_STATUS_BYTES = STATUS.size + CRC.size


class Flag(IntFlag):
    """Device-side flags of a frames report."""

    OVERRUN = 0x01  # the device's buffer overflowed; frames were dropped before this report
    SATURATED = 0x02  # at least one sample in this report sits at the ADC maximum
    BOOT = 0x04  # first report since power-up or reset
    TARED = 0x08  # the device applied a tare (zero offset) to these samples


class SampleFormat(IntEnum):
    U8 = 0
    U12 = 1  # two samples in three bytes, little-endian bit stream
    U16 = 2

    @classmethod
    def for_bits(cls, adc_bits: int) -> SampleFormat:
        if adc_bits <= 8:
            return cls.U8
        return cls.U12 if adc_bits <= 12 else cls.U16

    @property
    def dtype(self) -> type[np.unsignedinteger]:
        return np.uint8 if self is SampleFormat.U8 else np.uint16


class Command(IntEnum):
    START = 1
    STOP = 2
    SET_RATE = 3  # argument: rate in mHz
    TARE = 4


class Status(IntEnum):
    OK = 0
    BAD_CRC = 1
    UNKNOWN_COMMAND = 2
    OUT_OF_RANGE = 3


def payload_size(fmt: SampleFormat, samples: int) -> int:
    if fmt is SampleFormat.U8:
        return samples
    if fmt is SampleFormat.U16:
        return 2 * samples
    return (3 * samples + 1) // 2


def report_size(fmt: SampleFormat, frames: int, taxels: int) -> int:
    """Bytes of a frames report from its report ID to its CRC (HID padding excluded)."""
    return OVERHEAD + payload_size(fmt, frames * taxels)


def frames_per_report(taxels: int, fmt: SampleFormat, report_bytes: int = HID_REPORT_BYTES) -> int:
    """How many frames fit one report of ``report_bytes`` (at least 1: larger skins need
    larger reports, i.e. a high-speed HID endpoint or the bulk endpoint)."""
    n = 1
    while n < 255 and report_size(fmt, n + 1, taxels) <= report_bytes:
        n += 1
    return n


def pack_samples(fmt: SampleFormat, samples: npt.NDArray[np.integer]) -> bytes:
    flat = np.ascontiguousarray(samples).reshape(-1)
    if fmt is SampleFormat.U8:
        return flat.astype(np.uint8).tobytes()
    if fmt is SampleFormat.U16:
        return flat.astype("<u2").tobytes()
    v = flat.astype(np.uint16) & 0x0FFF
    odd = v.size % 2
    if odd:
        v = np.concatenate([v, np.zeros(1, np.uint16)])
    a, b = v[0::2], v[1::2]
    out = np.empty((a.size, 3), np.uint8)
    out[:, 0] = a & 0xFF
    out[:, 1] = (a >> 8) | ((b & 0x0F) << 4)
    out[:, 2] = b >> 4
    raw = out.tobytes()
    return raw[:-1] if odd else raw


def unpack_samples(
    fmt: SampleFormat, payload: bytes | bytearray | memoryview, count: int
) -> npt.NDArray[np.unsignedinteger]:
    """``count`` samples from ``payload`` (uint8 for U8, uint16 otherwise)."""
    if fmt is SampleFormat.U8:
        return np.frombuffer(payload, np.uint8, count).copy()
    if fmt is SampleFormat.U16:
        return np.frombuffer(payload, "<u2", count).astype(np.uint16)
    nbytes = payload_size(fmt, count)
    raw = np.frombuffer(payload, np.uint8, nbytes)
    if count % 2:
        raw = np.concatenate([raw, np.zeros(1, np.uint8)])
    t = raw.reshape(-1, 3).astype(np.uint16)
    out = np.empty((t.shape[0], 2), np.uint16)
    out[:, 0] = t[:, 0] | ((t[:, 1] & 0x0F) << 8)
    out[:, 1] = (t[:, 1] >> 4) | (t[:, 2] << 4)
    return out.reshape(-1)[:count]


def encode_report(
    seq: int,
    t_us: int,
    taxels: npt.NDArray[np.integer],
    *,
    boot_id: int,
    period_us: int,
    flags: int = 0,
    fmt: SampleFormat = SampleFormat.U8,
    pad_to: int | None = None,
) -> bytes:
    """One frames report: ``taxels: [n, T]`` are frames ``seq .. seq+n-1``; the first was
    sampled at device time ``t_us`` and the rest every ``period_us``. ``pad_to`` zero-pads
    to a fixed HID report size."""
    if taxels.ndim != 2 or not 1 <= taxels.shape[0] <= 255 or not 1 <= taxels.shape[1] <= 65535:
        raise ConfigError(f"a report carries [1..255, 1..65535] samples, got {taxels.shape}")
    if not 1 <= boot_id <= 0xFFFF or not 1 <= period_us <= 0xFFFF:
        raise ConfigError(f"boot_id and period_us must be within 1..65535 (0 is malformed, "
                          f"PROTOCOL.md §4), got {boot_id} and {period_us}")
    n, t = taxels.shape
    head = HEADER.pack(
        REPORT_FRAMES, PROTOCOL_VERSION, flags & 0xFF, int(fmt), n, 0, t,
        boot_id, period_us, seq & 0xFFFFFFFF, t_us & 0xFFFFFFFF,
    )
    body = head + pack_samples(fmt, taxels)
    if len(body) + CRC.size > MAX_REPORT_BYTES:
        raise ConfigError(f"report of {len(body) + CRC.size} bytes exceeds {MAX_REPORT_BYTES}")
    out = body + CRC.pack(crc32(body))
    if pad_to is not None:
        if len(out) > pad_to:
            raise ConfigError(f"report of {len(out)} bytes does not fit {pad_to}")
        out += bytes(pad_to - len(out))
    return out


def frame_bulk(report: bytes) -> bytes:
    """Wrap one report (unpadded) for the bulk endpoint: sync, length, ~length, report."""
    n = len(report)
    return BULK_PREFIX.pack(SYNC, n, n ^ 0xFFFF) + report


def period_us_for(rate_hz: float) -> int:
    """A frames report's ``period_us`` for a skin sampled at ``rate_hz`` (rounded)."""
    return round(1e6 / rate_hz)


def device_info_problem(geometry: SensorGeometry, frames_per_report: int,
                        boot_id: int) -> str | None:
    """Why no protocol-v1 report stream could carry what a DEVICE_INFO says (§8), or None."""
    g, fmt = geometry, SampleFormat.for_bits(geometry.adc_bits)
    if not 1 <= frames_per_report <= 255:
        return f"frames per report must be within 1..255, got {frames_per_report}"
    if not 1 <= boot_id <= 0xFFFF:
        return f"boot_id must be nonzero (1..65535), got {boot_id}"
    period = period_us_for(g.rate_hz)
    if not 1 <= period <= 0xFFFF:
        return (f"a {g.rate_hz:g} Hz skin has a frame period of {period} µs, outside the "
                f"1..65535 µs a report's period_us holds")
    size = report_size(fmt, frames_per_report, g.taxels)
    if size > MAX_REPORT_BYTES:
        return (f"{frames_per_report} frame(s) of {g.rows}x{g.cols} {g.adc_bits}-bit samples "
                f"make a {size}-byte report; a report holds at most {MAX_REPORT_BYTES} bytes")
    return None


@dataclass(frozen=True)
class DeviceInfo:
    """The DEVICE_INFO feature report: what the skin says about itself. A skin that no
    report could carry (§8: frames per report, boot id, period, report size) is refused."""

    serial: str
    geometry: SensorGeometry
    frames_per_report: int = 1
    firmware: tuple[int, int, int] = (1, 0, 0)
    boot_id: int = 1  # random and nonzero on a real skin
    streaming: bool = False
    tared: bool = False
    bulk: bool = False

    def __post_init__(self) -> None:
        problem = device_info_problem(self.geometry, self.frames_per_report, self.boot_id)
        if problem is not None:
            raise ConfigError(f"not a protocol-v1 skin: {problem}")

    @property
    def sample_format(self) -> SampleFormat:
        return SampleFormat.for_bits(self.geometry.adc_bits)

    def encode(self) -> bytes:
        g = self.geometry
        flags = int(self.streaming) | int(self.tared) << 1 | int(self.bulk) << 2
        body = INFO.pack(
            REPORT_INFO, PROTOCOL_VERSION, g.rows, g.cols, round(g.rate_hz * 1000), g.adc_bits,
            int(self.sample_format), self.frames_per_report, flags, self.boot_id & 0xFFFF,
            *self.firmware, 0, self.serial.encode("ascii", "replace")[:16],
        )
        return body + CRC.pack(crc32(body))

    @classmethod
    def decode(cls, data: bytes | bytearray | list[int]) -> DeviceInfo:
        raw = bytes(data)
        if len(raw) < INFO.size + CRC.size:
            raise ProtocolError(f"DEVICE_INFO needs {INFO.size + CRC.size} bytes, got {len(raw)}")
        body = raw[: INFO.size]
        (crc,) = CRC.unpack_from(raw, INFO.size)
        if crc32(body) != crc:
            raise ProtocolError("DEVICE_INFO failed its CRC check")
        (rid, ver, rows, cols, rate_mhz, bits, _fmt, fpr, flags, boot, major, minor, patch, _,
         serial) = INFO.unpack(body)
        if rid != REPORT_INFO or ver != PROTOCOL_VERSION:
            raise ProtocolError(f"DEVICE_INFO id {rid:#x} version {ver}: not protocol version 1")
        try:
            geometry = SensorGeometry(rows, cols, rate_mhz / 1000.0, bits)
        except ConfigError as exc:
            raise ProtocolError(f"DEVICE_INFO describes an impossible skin: {exc}") from exc
        if _fmt != SampleFormat.for_bits(bits):
            raise ProtocolError(
                f"DEVICE_INFO says format {_fmt} for {bits}-bit samples; protocol v1 requires "
                f"{int(SampleFormat.for_bits(bits))} (the smallest that holds them)"
            )
        problem = device_info_problem(geometry, fpr, boot)
        if problem is not None:
            raise ProtocolError(f"DEVICE_INFO describes a skin no report could carry: {problem}")
        return cls(
            serial=serial.rstrip(b"\0").decode("ascii", "replace"), geometry=geometry,
            frames_per_report=fpr, firmware=(major, minor, patch), boot_id=boot,
            streaming=bool(flags & 1), tared=bool(flags & 2), bulk=bool(flags & 4),
        )


def encode_command(command: Command, argument: int = 0) -> bytes:
    body = COMMAND.pack(REPORT_COMMAND, PROTOCOL_VERSION, int(command), 0, argument & 0xFFFFFFFF)
    return body + CRC.pack(crc32(body))


def decode_status(data: bytes | bytearray | list[int]) -> tuple[Command | int, Status | int, int]:
    """``(last command, result, overrun count)`` from a STATUS feature report."""
    raw = bytes(data)
    if len(raw) < STATUS.size + CRC.size:
        raise ProtocolError(f"STATUS needs {STATUS.size + CRC.size} bytes, got {len(raw)}")
    (crc,) = CRC.unpack_from(raw, STATUS.size)
    if crc32(raw[: STATUS.size]) != crc:
        raise ProtocolError("STATUS failed its CRC check")
    rid, _ver, cmd, result, overruns = STATUS.unpack_from(raw)
    if rid != REPORT_STATUS:
        raise ProtocolError(f"expected a STATUS report, got id {rid:#x}")
    return cmd, result, overruns


def encode_status(command: int, result: int, overruns: int) -> bytes:
    body = STATUS.pack(REPORT_STATUS, PROTOCOL_VERSION, command, result, overruns & 0xFFFFFFFF)
    return body + CRC.pack(crc32(body))
