<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile of the tank stack's processes on one host (run, fleet, the
     tests), the default. Isolation in the transport: UDP only on the loopback interface (the
     sockets bind 127.0.0.1, so a datagram from another host reaches none of them, whatever
     peers it names) and shared memory, which is host-local; no multicast. Use it for nodes
     started by hand too:
       export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
       export ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT   (rmw_fastrtps then adds no transport of its own)
     The discovery and writer settings are those of fastdds_network.xml (the profile of
     network discovery, a test keeps them the same): Fast DDS announces a new participant 5
     times in 0.5 s, then every 3 s. Nodes that start together on a busy machine missed each
     other's first announcements, and a stack then connected 2.5 to 3 s after its nodes were
     up; with an announcement every 0.5 s it connects within about 0.5 s. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <!-- maxInitialPeersRange: the participants of one domain this one finds on the host (as
         rmw_fastrtps's LOCALHOST range: 32) -->
    <transport_descriptor>
      <transport_id>tank_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>tank_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="tank_stack" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>tank_loopback_udp</transport_id>
        <transport_id>tank_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
        <!-- a unicast locator and no multicast one: no multicast socket (it would bind 0.0.0.0) -->
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="tank_stack_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
  <!-- The response writer of every service (rmw_fastrtps loads the profile named "service").
       A service drops a response when its writer has not yet matched the client's response
       reader after max_blocking_time (default 0.1 s; rclpy then warns "failed to send response
       (timeout)" and the client never gets a reply). On a busy machine, and after a process of
       the domain was killed, that match took longer; the service now waits up to 1 s for it. -->
  <data_writer profile_name="service">
    <qos>
      <reliability><max_blocking_time><sec>1</sec><nanosec>0</nanosec></max_blocking_time></reliability>
    </qos>
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
