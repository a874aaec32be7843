<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile of the tank stack's processes (run, fleet, the tests).
     Fast DDS announces a new participant 5 times in 0.5 s, then every 3 s. Nodes that start
     together on a busy machine missed each other's first announcements, and a stack then
     connected 2.5 to 3 s after its nodes were up; with an announcement every 0.5 s it connects
     within about 0.5 s. Use it for nodes started by hand too:
       export FASTRTPS_DEFAULT_PROFILES_FILE=<this file> -->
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
</profiles>
