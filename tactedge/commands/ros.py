"""``tactedge ros``: a ROS 2 node that publishes a running daemon's predictions.

Topics under ``--namespace`` (default ``/tactedge``): ``predictions``
(``std_msgs/String``, one JSON object per window), ``model`` (latched), the daemon's
health on ``/diagnostics``, and the service ``reload`` (``std_srvs/Trigger``). It
reconnects when the daemon restarts and stops cleanly on SIGINT/SIGTERM
(``docs/ros.md``). Needs the ``ros`` extra: ``pip install 'tactedge[ros]'``.
"""

from __future__ import annotations

import argparse
import logging
import os

__all__ = ["add_arguments", "run"]

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("socket", nargs="?", default=None,
                        help="daemon socket (default: the one the daemon uses)")
    parser.add_argument("--namespace", default="tactedge",
                        help="ROS namespace of the topics and the service (default tactedge)")
    parser.add_argument("--node-name", default="tactedge_bridge", help="ROS node name")
    parser.add_argument("--frame-id", default="tactile_skin",
                        help="frame_id of the skin in the messages (default tactile_skin)")
    parser.add_argument("--frames", action="store_true",
                        help="also publish every raw taxel frame on <ns>/frames "
                             "(sensor_msgs/Image, best effort; off by default)")


def run(args: argparse.Namespace) -> int:
    # rclpy and the message packages: the 'ros' extra (a missing one names it)
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from tactedge.ros.node import BridgeConfig, TactileBridge  # why: imports rclpy ('ros' extra)

    # Fast DDS's default hands each message to a sending thread of its own: one more thread
    # to be scheduled between the daemon's line and the subscriber, which a loaded robot
    # computer pays for in latency (docs/results/ros-bridge.md). The user's setting wins.
    os.environ.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "SYNCHRONOUS")
    cfg = BridgeConfig(socket=args.socket, namespace=args.namespace, node_name=args.node_name,
                       frame_id=args.frame_id, frames=args.frames)
    # The CLI's handlers stay: SIGINT and SIGTERM raise KeyboardInterrupt in this thread,
    # which the spin below gives control back to every 0.1 s.
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    executor = SingleThreadedExecutor(context=context)
    bridge = TactileBridge(cfg, context=context)
    executor.add_node(bridge.node)
    log.info("bridging the daemon to ROS 2 under /%s", cfg.namespace.strip("/"))
    try:
        while context.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        bridge.close()
        executor.shutdown()
        context.try_shutdown()
    return 0
