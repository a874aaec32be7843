<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile of the tank stack's processes with network discovery (run and
     fleet with the network-discovery option, ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET): Fast DDS's
     own transports (UDPv4 on every interface, shared memory), so every host of the subnet can
     match the stack. Its discovery and writer settings are those of fastdds_discovery.xml, the
     default profile (a test keeps them the same; the reasons are given there). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="tank_stack" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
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
