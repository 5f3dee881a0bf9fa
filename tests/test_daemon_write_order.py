"""The I/O thread's write path and the serving thread's direct send keep a client's lines in
order: a line the I/O thread has taken from the queue is pending until it is written, so a
line published meanwhile waits behind it."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

from daemon_harness import HANG_S

from tactedge.daemon.server import SocketServer, bind_socket


def _lines(sock: socket.socket, n: int) -> list[bytes]:
    buf = b""
    while buf.count(b"\n") < n:
        data = sock.recv(65536)
        assert data, "the server closed the connection"
        buf += data
    return buf.split(b"\n")[:n]


def test_a_line_published_while_the_io_thread_takes_one_goes_out_after_it(
        tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    srv = SocketServer(bind_socket(path, None), path, lambda: b'{"event":"hello"}\n',
                       lambda cid, req: None)
    peer = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    peer.settimeout(HANG_S)
    try:
        peer.connect(str(path))
        srv._accept()  # hello queued and written (this thread stands for the I/O thread)
        assert _lines(peer, 1) == [b'{"event":"hello"}']
        (client,) = srv._clients.values()
        srv.send_to(client.id, b'{"ok":true,"id":"A"}\n')  # queued for the I/O thread

        real = srv._lock

        class PublishWhenReleased:
            """The table's lock, which lets the serving thread publish at the first moment
            the I/O thread lets go of it: right after it took line A from the queue."""
            fired = False

            def __enter__(self) -> Any:
                real.acquire()
                return self

            def __exit__(self, *exc: object) -> None:
                real.release()
                if not PublishWhenReleased.fired:
                    PublishWhenReleased.fired = True
                    srv.publish("prediction", b'{"event":"prediction","id":"B"}\n')

        srv._lock = PublishWhenReleased()  # type: ignore[assignment]
        try:
            srv._write(client)
        finally:
            srv._lock = real
        assert PublishWhenReleased.fired
        srv._write(client)  # whatever the publish queued
        assert _lines(peer, 2) == [b'{"ok":true,"id":"A"}', b'{"event":"prediction","id":"B"}']
    finally:
        peer.close()
        srv._listen.close()
