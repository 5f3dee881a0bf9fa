"""The integrity digest: one implementation, shared by the export and the runtime."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tactedge.runtime import integrity


def _doc(record: dict[str, str]) -> bytes:
    return b"head" + json.dumps({"report": {"integrity": record}}).encode() + b"tail"


def test_seal_then_check_round_trip_and_a_flipped_byte_fails() -> None:
    data, digest = integrity.seal(_doc)
    record = {"algorithm": integrity.ALGORITHM, "sha256": digest}
    assert integrity.check(data, record)
    flipped = bytearray(data)
    flipped[1] ^= 0x01
    assert not integrity.check(bytes(flipped), record)


def test_seal_refuses_a_build_without_exactly_one_placeholder() -> None:
    with pytest.raises(ValueError, match="exactly once"):
        integrity.seal(lambda rec: _doc(rec) + integrity.PLACEHOLDER.encode())


@pytest.mark.parametrize(
    "record",
    [None, {}, {"algorithm": "md5", "sha256": "0" * 64}, {"algorithm": integrity.ALGORITHM}],
)
def test_check_refuses_unknown_records(record: object) -> None:
    data, _ = integrity.seal(_doc)
    assert not integrity.check(data, record)


def test_export_uses_the_runtime_implementation() -> None:
    pytest.importorskip("torch")
    from tactedge.export import integrity as export_integrity

    assert export_integrity.seal is integrity.seal
    assert export_integrity.check is integrity.check


def test_the_digest_module_needs_neither_onnx_nor_torch() -> None:
    code = (
        "import sys; import tactedge.runtime.integrity, tactedge.runtime.bundle; "
        "print(sorted(m for m in ('torch', 'onnx') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
