"""lapd's Fast DDS profile does the LOCALHOST discovery range itself (lapd_msgs_py.dds): the
range handed to rmw is changed only for LOCALHOST, Fast DDS and lapd's own profile."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapd_msgs_py.dds import REQUESTED_RANGE_ENV, apply_loopback_profile, is_loopback_profile

PROFILE = Path(__file__).resolve().parents[1] / "lapd_ws" / "config" / "fastdds_loopback.xml"


def test_the_shipped_profile_is_the_loopback_profile():
    assert is_loopback_profile(str(PROFILE))
    text = PROFILE.read_text()
    # What makes it LOCALHOST by itself: loopback-only UDP, unicast peers on 127.0.0.1, no multicast.
    assert "<address>127.0.0.1</address>" in text and "<initialPeersList>" in text
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text
    assert "metatrafficMulticastLocatorList" not in text and "239.255" not in text


def test_localhost_with_the_profile_hands_rmw_system_default():
    environ = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
               "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE)}
    assert apply_loopback_profile(environ)
    assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert environ[REQUESTED_RANGE_ENV] == "LOCALHOST"
    assert not apply_loopback_profile(environ)  # once


@pytest.mark.parametrize("change", [
    {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"},        # a cell on a network: the user's choice
    {"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"},
    {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"},        # the profile is Fast DDS's
    {"FASTRTPS_DEFAULT_PROFILES_FILE": ""},              # no profile
    {"FASTRTPS_DEFAULT_PROFILES_FILE": "/nonexistent/profile.xml"},
])
def test_anything_else_is_left_as_it_is(tmp_path, change):
    environ = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
               "FASTRTPS_DEFAULT_PROFILES_FILE": str(PROFILE), **change}
    before = dict(environ)
    assert not apply_loopback_profile(environ)
    assert environ == before


def test_a_profile_of_your_own_is_left_as_it_is(tmp_path):
    own = tmp_path / "own.xml"
    own.write_text('<dds><profiles><participant profile_name="mine" is_default_profile="true"/></profiles></dds>')
    environ = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "FASTDDS_DEFAULT_PROFILES_FILE": str(own)}
    assert not apply_loopback_profile(environ)
    assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
