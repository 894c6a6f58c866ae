<?xml version="1.0" encoding="UTF-8" ?>
<!--
  lapd's default Fast DDS profile (selected by lapd_ws/env.sh unless you set
  FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE yourself).

  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST only limits discovery: the default transports still
  listen on 0.0.0.0 and on every interface address.  This profile replaces them by shared
  memory and UDPv4 on 127.0.0.1 only, and does the LOCALHOST range itself: discovery by
  unicast to the 127.0.0.1 peers of the domain (up to 32 participants, as rmw_fastrtps's
  LOCALHOST), no multicast.  Under LOCALHOST every lapd process hands rmw SYSTEM_DEFAULT
  (lapd_msgs_py.dds), so that rmw adds no transport of its own: every socket is on 127.0.0.1.
  Opening the graph to a cell on a network, and what that exposes: docs/graph.md,
  "Network exposure".
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>lapd_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>lapd_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="lapd_loopback" is_default_profile="true">
      <rtps>
        <builtin>
          <!-- An unspecified unicast locator (the whitelist makes it 127.0.0.1): no multicast. -->
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>0.0.0.0</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
        <userTransports>
          <transport_id>lapd_shm</transport_id>
          <transport_id>lapd_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
