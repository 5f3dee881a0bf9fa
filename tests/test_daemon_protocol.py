"""The daemon's pieces on their own: request parsing, encoding, config, names, notify."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from tactedge.daemon import protocol
from tactedge.daemon.config import DaemonConfig, default_socket_path, load_toml
from tactedge.daemon.notify import Notifier
from tactedge.daemon.service import resolve_model_name
from tactedge.errors import ConfigError, DaemonError


@pytest.mark.parametrize(
    ("line", "kind", "args", "rid"),
    [
        (b"status", "status", {}, None),
        (b"  status  \r", "status", {}, None),
        (b'reload {"model": "b.onnx"}', "reload", {"model": "b.onnx"}, None),
        (b'{"request": "reload", "id": 3}', "reload", {}, 3),
        (b'subscribe {"events": ["status"], "probabilities": false, "id": "x"}', "subscribe",
         {"events": ["status"], "probabilities": False}, "x"),
    ],
)
def test_requests_parse(line: bytes, kind: str, args: dict, rid: object) -> None:  # type: ignore[type-arg]
    req = protocol.parse_request(line)
    assert (req.kind, req.args, req.id) == (kind, args, rid)


@pytest.mark.parametrize(
    ("line", "why"),
    [
        (b"", "empty"),
        (b"hello", "unknown request"),
        (b'{"request": 1}', "unknown request"),
        (b'{"id": 1}', "unknown request"),
        (b'status {"request": "reload"}', "once"),
        (b'{"request": "status", "id": [1]}', "'id'"),
        (b'{"request": "status", "id": true}', "'id'"),
        (b'subscribe {"probabilities": "yes"}', "true or false"),
        (b'subscribe {"events": "status"}', "list"),
        (b'reload {"model": null, "path": "/etc/passwd"}', "unknown argument"),
        (b"reload [1]", "JSON object"),
        (b"{" * 3000, "malformed JSON"),
        (b"\x80", "UTF-8"),
    ],
)
def test_bad_requests_are_refused_with_a_reason(line: bytes, why: str) -> None:
    with pytest.raises(protocol.RequestError, match=why):
        protocol.parse_request(line)


def test_reply_keeps_the_id_and_the_dropped_count_is_spliced_in() -> None:
    r = json.loads(protocol.reply("status", "a", False, "no"))
    assert r == {"event": "reply", "request": "status", "ok": False, "id": "a", "error": "no"}
    line = protocol.encode({"event": "prediction", "seq": 5})
    assert json.loads(protocol.with_dropped(line, 12)) == {"event": "prediction", "seq": 5,
                                                           "dropped": 12}
    with pytest.raises(ValueError):
        protocol.encode({"x": float("nan")})  # never on the wire


def test_prediction_lines_carry_probabilities_only_when_asked() -> None:
    import numpy as np

    from tactedge.runtime.classifier import Prediction

    p = Prediction("felt", 2, 0.5, np.array([0.25, 0.25, 0.5], np.float32), 100, 1.5, 1.0, 9,
                   "ab" * 32)
    plain, none = protocol.prediction_lines(p, 1, 12.5, 1, False)
    assert none is None and "probabilities" not in json.loads(plain)
    plain, full = protocol.prediction_lines(p, 1, 12.5, 1, True)
    doc = json.loads(full or b"")
    assert doc["probabilities"] == [0.25, 0.25, 0.5] and doc["model"] == "ab" * 32
    assert {k: v for k, v in doc.items() if k != "probabilities"} == json.loads(plain)
    nan = Prediction("felt", 2, 0.5, p.probabilities, 100, float("nan"))
    assert json.loads(protocol.prediction_lines(nan, 2, 1.0, 1, False)[0])["latency_ms"] is None


def test_config_file_keys_are_flags_and_flags_win(tmp_path: Path) -> None:
    f = tmp_path / "d.toml"
    f.write_text('source = "sim://"\nmodels-dir = "/m"\nfuse = 3\nstatus_period = 2\n')
    values = load_toml(f)
    assert values == {"source": "sim://", "models_dir": "/m", "fuse": 3, "status_period": 2.0}
    cfg = DaemonConfig.build(values, {"fuse": 5, "source": None, "group": "robot"})
    assert (cfg.source, cfg.fuse, cfg.group, cfg.models_dir) == ("sim://", 5, "robot", "/m")
    for text, why in [('sourse = "x"', "unknown key 'sourse'"), ('fuse = "3"', "'fuse' must be"),
                      ("stride = true", "'stride' must be"), ("status_period = 1.5e", "TOML")]:
        f.write_text(text)
        with pytest.raises(ConfigError, match=why):
            load_toml(f)
    with pytest.raises(ConfigError, match="cannot read"):
        load_toml(tmp_path / "missing.toml")
    for bad in ({"fuse": 0}, {"log_format": "xml"}, {"stride": 0}, {"client_queue": 0},
                {"status_period": 0.0}):
        with pytest.raises(ConfigError):
            DaemonConfig(**bad)  # type: ignore[arg-type]


def test_default_socket_path(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/tactedge:/run/other")
    assert default_socket_path() == Path("/run/tactedge/tactedge.sock")
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_socket_path() == tmp_path / "tactedge" / "tactedge.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert default_socket_path() == Path(f"/tmp/tactedge-{os.getuid()}/tactedge.sock")
    monkeypatch.setenv("TACTEDGE_SOCKET", "/x/y.sock")
    assert default_socket_path(for_client=True) == Path("/x/y.sock")


def test_model_names_stay_inside_the_models_dir(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    (models / "a.onnx").write_bytes(b"x")
    (tmp_path / "secret").write_bytes(b"x")
    (models / "link.onnx").symlink_to(tmp_path / "secret")
    (models / "inside.onnx").symlink_to(models / "a.onnx")
    (models / "sub").mkdir()
    assert resolve_model_name(str(models), "a.onnx") == models / "a.onnx"
    assert resolve_model_name(str(models), "inside.onnx") == models / "a.onnx"
    for name in ["../secret", "/etc/passwd", "sub/a.onnx", "..", ".", "", ".a", "a\0b",
                 "link.onnx", "sub", "nope.onnx", "..\\secret"]:
        with pytest.raises(DaemonError):
            resolve_model_name(str(models), name)
    with pytest.raises(DaemonError, match="--models-dir"):
        resolve_model_name(None, "a.onnx")


def _listen(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(10)
    return s


def test_notify_speaks_to_paths_and_abstract_sockets(tmp_path: Path, monkeypatch) -> None:
    name = f"tactedge-test-{os.getpid()}"
    for env, bind in [(str(tmp_path / "n.sock"), str(tmp_path / "n.sock")),
                      ("@" + name, "\0" + name)]:
        listener = _listen(bind)
        monkeypatch.setenv("NOTIFY_SOCKET", env)
        monkeypatch.setenv("WATCHDOG_USEC", "2000000")
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        n = Notifier.from_env()
        assert n.enabled and n.watchdog_interval == 1.0
        n.ready("serving")
        n.watchdog()
        n.status("x\ny")
        n.reloading()
        n.stopping()
        got = [listener.recv(4096).decode() for _ in range(5)]
        assert got[:3] == ["READY=1\nSTATUS=serving", "WATCHDOG=1", "STATUS=x y"]
        assert got[3].startswith("RELOADING=1\nMONOTONIC_USEC=") and got[4] == "STOPPING=1"
        n.close()
        listener.close()


def test_notify_is_silent_without_a_socket_and_never_raises(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "1000")
    n = Notifier.from_env()
    assert not n.enabled and n.watchdog_interval is None
    n.ready()
    n.watchdog()
    gone = Notifier(str(tmp_path / "nobody.sock"), 1000)
    gone.ready()  # a manager that went away: logged once, never raised
    gone.stopping()
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "n.sock"))
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert Notifier.from_env().watchdog_interval is None  # another process's watchdog


def test_the_private_socket_folder_must_be_ours_and_closed(tmp_path: Path) -> None:
    from tactedge.daemon.config import private_dir

    fresh = tmp_path / "fresh"
    private_dir(fresh)
    assert (fresh.stat().st_mode & 0o777) == 0o700
    private_dir(fresh)  # again: fine
    fresh.chmod(0o755)
    with pytest.raises(ConfigError, match="open to others"):
        private_dir(fresh)
    (tmp_path / "link").symlink_to(fresh)
    with pytest.raises(ConfigError, match="symlink"):
        private_dir(tmp_path / "link")


def test_the_prediction_template_parses_to_the_json_dumps_event() -> None:
    """The bytes template (the serving path) against json.dumps (the definition)."""
    import math

    import numpy as np

    from tactedge.runtime.classifier import Prediction

    rng = np.random.default_rng(11)
    labels = [None, "felt", 'say "oak"', "back\\slash", "ünïcode ✓", "100% cotton", "tab\there"]
    specials = [0.0, -0.0, 1.0, 0.5, 1e-7, 5e-7, 0.9999995, 123456.789012345, 1e-300,
                2.5e-5, 0.00015, 1e15 + 0.5]
    n = 0
    for i in range(3000):
        label = labels[i % len(labels)]
        k = 3 + i % 40
        probs = rng.dirichlet(np.ones(k)).astype(np.float32)
        if i % 13 == 0:
            probs[rng.integers(k)] = rng.choice(specials)
        vals = [float(rng.choice(specials)) if rng.random() < 0.2 else float(v)
                for v in rng.exponential(3.0, 4)]
        conf = float(probs.max()) if label is not None else 0.0
        p = Prediction(label, -1 if label is None else int(probs.argmax()), conf,
                       probs if label is not None else np.zeros(0, np.float32),
                       int(rng.integers(0, 2**40)), vals[0], vals[1], int(rng.integers(0, 2**33)),
                       f"{int(rng.integers(0, 2**62)):032x}" + ("" if i % 5 else "é"))
        seq, fused = int(rng.integers(1, 10**9)), int(rng.integers(0, 4))
        t_host = vals[2] * 1e4
        for probabilities in (False, True):
            got = protocol.prediction_lines(p, seq, t_host, fused, probabilities)
            want = protocol._prediction_lines_json(p, seq, t_host, fused, probabilities)
            assert [None if g is None else json.loads(g) for g in got] == [
                None if w is None else json.loads(w) for w in want]
            assert all(g is None or g.endswith(b"}\n") and b"\n" not in g[:-1] for g in got)
            n += 1
    assert n == 6000
    # non-finite values: the json.dumps path, as before (null, or refused)
    bad = Prediction("felt", 0, math.nan, np.array([1.0], np.float32), 1, 2.0, math.inf, 3)
    doc = json.loads(protocol.prediction_lines(bad, 1, 5.0, 1, False)[0])
    assert doc["confidence"] is None and doc["inference_ms"] is None
    nanp = Prediction("felt", 0, 0.5, np.array([np.nan], np.float32), 1, 2.0, 1.0, 3)
    with pytest.raises(ValueError):
        protocol.prediction_lines(nanp, 1, 5.0, 1, True)
    # with_dropped still splices into a template line
    line = protocol.prediction_lines(nanp, 1, 5.0, 1, False)[0]
    assert json.loads(protocol.with_dropped(line, 4))["dropped"] == 4
