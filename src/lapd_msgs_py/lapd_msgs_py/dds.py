"""DDS on loopback for real: lapd's Fast DDS profile implements the LOCALHOST discovery range.

Why: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (exported by every lapd script, rule 1 of
the project) limits discovery only.  Under it rmw_fastrtps adds a UDPv4 transport of its own,
without an interface whitelist, to whatever the Fast DDS profile sets up; Fast DDS then opens a
pair of send sockets per process on 0.0.0.0 and on the interface address (docs/graph.md,
"Network exposure").  lapd's profile (``lapd_ws/config/fastdds_loopback.xml``, selected by
``lapd_ws/env.sh``) sets up UDPv4 on 127.0.0.1 only (no shared memory: see the profile), with unicast discovery
to the 127.0.0.1 peers and no multicast: the LOCALHOST range, done by the transport itself.

:func:`apply_loopback_profile` is called by every lapd process before ``rclpy.init``: when
the range asked for is LOCALHOST, the rmw is Fast DDS and the profile in force is lapd's, it
hands rmw the range SYSTEM_DEFAULT for this process, so that rmw adds nothing and the profile
alone decides: every socket is on 127.0.0.1.  A participant of another program with plain
LOCALHOST (a driver, a test client) discovers lapd's and is discovered by it as before: both
send discovery to the 127.0.0.1 ports of the domain.  Any other range (SUBNET for a cell on a
network), another rmw or a profile of your own: nothing is changed.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PROFILE_ENVS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: The participant profile name that marks lapd's loopback profile.
LOOPBACK_PROFILE_NAME = "lapd_loopback"
#: Set to the range that was asked for when :func:`apply_loopback_profile` took it over.
REQUESTED_RANGE_ENV = "LAPD_REQUESTED_DISCOVERY_RANGE"
FASTDDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")


def is_loopback_profile(path: str) -> bool:
    """Whether the Fast DDS profile file at ``path`` is lapd's loopback profile."""
    try:
        with open(path, encoding="utf-8") as profile:
            return f'profile_name="{LOOPBACK_PROFILE_NAME}"' in profile.read()
    except OSError:
        return False


def apply_loopback_profile(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Let lapd's loopback profile implement ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.

    Returns whether the range handed to rmw was changed (LOCALHOST -> SYSTEM_DEFAULT, the
    LOCALHOST asked for kept in ``LAPD_REQUESTED_DISCOVERY_RANGE``).  Call it before
    ``rclpy.init``.
    """
    if environ.get(RANGE_ENV, "").strip().upper() != "LOCALHOST":
        return False
    if environ.get("RMW_IMPLEMENTATION", "").strip() not in FASTDDS_RMWS:
        return False
    profile = next((environ[name] for name in PROFILE_ENVS if environ.get(name)), "")
    if not profile or not is_loopback_profile(profile):
        return False
    environ[REQUESTED_RANGE_ENV] = environ[RANGE_ENV]
    environ[RANGE_ENV] = "SYSTEM_DEFAULT"
    return True
