"""The wire room: protocol version 1 between the skin's firmware and the host.

- :mod:`tactedge.wire.crc` — the protocol's CRC-32;
- :mod:`tactedge.wire.layouts` — byte layouts, constants and the encoders (pure layout);
- :mod:`tactedge.wire.decoder` — the streaming decoder from reports or bytes to frames.

``firmware_protocol/PROTOCOL.md`` is the normative text.
"""
