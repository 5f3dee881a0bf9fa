"""What a decoder saw: one counter per kind of anomaly (PROTOCOL.md §9)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["DecoderCounters"]


@dataclass
class DecoderCounters:
    """What the decoder saw (PROTOCOL.md §9 defines each). Corrupt input is
    ``crc_errors + malformed``; on a bulk stream each of those is one frame start (§7)."""

    reports: int = 0  # CRC-valid reports of the stream's layout, delivered or not
    frames: int = 0  # frames delivered
    crc_errors: int = 0  # reports (bulk: frame starts) with a plausible header whose CRC failed
    malformed: int = 0  # impossible header: id/version/format/count/taxels/boot id/period/length
    wrong_layout: int = 0  # CRC-valid reports whose taxel count or format is not the stream's
    relearns: int = 0  # an unpinned decoder adopted another layout (RELEARN_AFTER reports)
    lost: int = 0  # frames missing by sequence number within one boot (exact count)
    gaps: int = 0  # discontinuities marked in lost_before (losses, resets, reconnects)
    duplicates: int = 0  # frames received again, dropped
    late: int = 0  # frames that arrived after their gap was reported, dropped
    resets: int = 0  # device resets: boot id changed or sequence restarted
    overruns: int = 0  # delivered reports the device flagged OVERRUN
    saturated: int = 0  # delivered reports the device flagged SATURATED
    garbage_bytes: int = 0  # bulk bytes not part of a CRC-valid frame (each counted once)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

