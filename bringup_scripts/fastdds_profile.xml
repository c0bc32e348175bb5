<?xml version="1.0" encoding="UTF-8"?>
<!--
  The stack's DDS transport, chosen on purpose (loaded through FASTRTPS_DEFAULT_PROFILES_FILE and
  FASTDDS_DEFAULT_PROFILES_FILE, both set by bringup_scripts/env.sh, so every node, test and bench loads it).

  UDPv4 only: Fast DDS's default shared-memory transport is off (useBuiltinTransports=false), and so is data
  sharing. With shared memory a sender pushes into the receiver's port under an interprocess mutex (timeout
  1,000 ms); a peer stopped while it held that mutex (SIGSTOP, a debugger, a process swapped out) froze the
  executor's tick thread in rcl_publish for up to a second. Over UDP a send never waits for a receiver: a
  stopped peer's socket buffer fills and further datagrams to it are dropped (best-effort topics) or repeated
  later (reliable ones, KEEP_LAST: the writer never blocks on a reader that does not acknowledge), and
  non_blocking_send makes sure a full send buffer drops instead of blocking.

  rmw_fastrtps adds a shared-memory transport to every participant whatever the profile says when
  ROS_AUTOMATIC_DISCOVERY_RANGE is LOCALHOST, so env.sh sets SYSTEM_DEFAULT (the profile as it is) and the
  profile keeps discovery on this host itself: the transport only uses the loopback interface (interfaceWhiteList),
  discovery goes to the loopback peers (initialPeersList, maxInitialPeersRange 32 as rmw's LOCALHOST mode), never
  to a multicast group.

  Socket buffers of 4 MiB (the kernel's net.core.rmem_max/wmem_max cap them; the default 208 KiB holds barely
  one 224x224 image) absorb the bursts of three 150 KB camera frames and 500 Hz joint states while a
  subscriber's executor is busy: the recorder's losses were measured with bench/recorder.py.
  tests/bringup/test_peer_stall.py stops each peer of the stack 20 times and checks the executor never pauses.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>wayvla_udpv4</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <non_blocking_send>true</non_blocking_send>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="wayvla_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>wayvla_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <!-- discovery on this host only (what ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST did): unicast to the
               loopback peers, no multicast -->
          <avoid_builtin_multicast>true</avoid_builtin_multicast>
          <metatrafficUnicastLocatorList>
            <locator><udpv4/></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>

    <data_writer profile_name="wayvla_writer" is_default_profile="true">
      <qos>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
    </data_writer>

    <data_reader profile_name="wayvla_reader" is_default_profile="true">
      <qos>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
    </data_reader>
  </profiles>
</dds>
