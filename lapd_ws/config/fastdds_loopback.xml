<?xml version="1.0" encoding="UTF-8" ?>
<!--
  lapd's default Fast DDS profile (selected by lapd_ws/env.sh unless you set
  FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_DEFAULT_PROFILES_FILE yourself).

  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST only limits discovery: the default transports still
  listen on 0.0.0.0 and on every interface address.  This profile replaces them by UDPv4 on
  127.0.0.1 only, and does the LOCALHOST range itself: discovery by
  unicast to the 127.0.0.1 peers of the domain (up to 32 participants, as rmw_fastrtps's
  LOCALHOST), no multicast.  Under LOCALHOST every lapd process hands rmw SYSTEM_DEFAULT
  (lapd_msgs_py.dds), so that rmw adds no transport of its own: every socket is on 127.0.0.1.
  No shared-memory transport: a writer pushing into a reader's shared-memory port takes that
  port's interprocess mutex (no priority inheritance), and a normal-priority holder preempted
  by the SCHED_FIFO control loop kept the supervisor, at FIFO priority 30, blocked in a
  publish for 0.26-0.36 s (py-spy, native stacks: SharedMemManager::Port::try_push ->
  interprocess_mutex::lock; in 3 of 3 runs of the example-driver graph test, none in 3 runs
  over UDPv4 alone; docs/graph.md, "Network exposure").
  Opening the graph to a cell on a network, and what that exposes: docs/graph.md,
  "Network exposure".
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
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
          <transport_id>lapd_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
