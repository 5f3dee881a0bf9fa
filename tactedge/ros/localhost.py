"""ROS 2 traffic that never leaves the machine: for tests, benchmarks, a bench-top robot.

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps discovery on the loopback, but Fast DDS
still announces (and may be sent data on) every interface's address. The profile below
leaves it two transports, shared memory and UDP on 127.0.0.1 only, so every datagram
goes to 127.0.0.1 (checked with ``strace -e sendto,sendmsg`` on a publishing node).
"""

from __future__ import annotations

import os
import random
from pathlib import Path

__all__ = ["FASTDDS_LOCALHOST_PROFILE", "localhost_env"]

FASTDDS_LOCALHOST_PROFILE = """\
<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="tactedge_localhost_only" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm</transport_id>
          <transport_id>loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def localhost_env(folder: str | os.PathLike[str], domain_id: int | None = None
                  ) -> dict[str, str]:
    """Environment variables for a ROS 2 process that talks to this machine only, on
    ``domain_id`` (default: a random one of 1..100, so that parallel runs do not meet).
    Writes the Fast DDS profile into ``folder``."""
    profile = Path(folder) / "fastdds-localhost.xml"
    profile.write_text(FASTDDS_LOCALHOST_PROFILE, encoding="utf-8")
    domain = random.randint(1, 100) if domain_id is None else domain_id
    return {
        "ROS_DOMAIN_ID": str(domain),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "FASTDDS_DEFAULT_PROFILES_FILE": str(profile),
    }
