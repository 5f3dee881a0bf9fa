"""The service on the robot hand: ``tactedge daemon`` and its clients.

- :mod:`~tactedge.daemon.config`: settings (TOML file + flags) and the socket's default path;
- :mod:`~tactedge.daemon.protocol`: the NDJSON socket protocol, version 1
  (``docs/daemon-protocol.md``);
- :mod:`~tactedge.daemon.server`: the Unix socket server (the socket file, one I/O thread),
  over :mod:`~tactedge.daemon.clients` (each client's bounded queue, the table the serving
  thread publishes to);
- :mod:`~tactedge.daemon.notify`: the systemd notify protocol;
- :mod:`~tactedge.daemon.service`: the serving loop (read, classify, publish, swap a model in),
  over its named parts: :mod:`~tactedge.daemon.ordering` (replies in each client's order),
  :mod:`~tactedge.daemon.reloads` (reload coordination, over
  :mod:`~tactedge.daemon.reloader`'s preparations off the loop),
  :mod:`~tactedge.daemon.status` (hello, status periods, the status line) and
  :mod:`~tactedge.daemon.model_files` (which bundle files may be read, and how);
- :mod:`~tactedge.daemon.client`: :class:`DaemonClient`, the SDK side.

Robot-side only: numpy, onnxruntime, cffi; never torch, never the onnx package.
"""
