"""ROS 2 for the robot's integrators: ``tactedge ros``, a node that bridges the daemon.

- :mod:`~tactedge.ros.diagnostics`: the OK / WARN / ERROR rules of ``/diagnostics``
  (no ROS needed);
- :mod:`~tactedge.ros.node`: :class:`~tactedge.ros.node.TactileBridge`, the node
  (needs the ``ros`` extra: ``pip install 'tactedge[ros]'``).

A client of the daemon's socket (``docs/daemon-protocol.md``); nothing here runs in
the daemon. Topics, types, QoS and the unit: ``docs/ros.md``.
"""
