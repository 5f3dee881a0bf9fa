"""A ROS 2 node that reacts to a material: `tactedge ros &`, then `python ros_listener.py denim`."""
import json
import sys
from contextlib import suppress

import rclpy
from rclpy.executors import ExternalShutdownException
from std_msgs.msg import String

want, least = sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else 0.8
rclpy.init()
node = rclpy.create_node("ros_listener")


def on_prediction(msg: String) -> None:
    p = json.loads(msg.data)  # one window: label, confidence, seq, t_end, ... (docs/ros.md)
    if p["label"] == want and p["confidence"] >= least:
        print(f"touching {want} ({p['confidence']:.2f}), window #{p['seq']}", flush=True)


node.create_subscription(String, "/tactedge/predictions", on_prediction, 10)  # reliable
with suppress(KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C: a quiet stop
    rclpy.spin(node)
