<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tank_plant</name>
  <version>0.1.0</version>
  <description>The conical liquid storage tank: its model and parameters (pure Python) and the simulated plant node.</description>
  <maintainer email="maintainers@example.org">Tank MPC maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <!-- From PyPI, by requirements-ros.txt (README, "With a real ROS 2 Jazzy install").
       casadi-pip is the rosdep key of rosdistro's rosdep/python.yaml: with the virtual
       environment active, rosdep finds casadi there and installs nothing.
       The model is written once for floats and CasADi symbols. -->
  <exec_depend>casadi-pip</exec_depend>
  <!-- The OPC UA bridge and the PLC stand-in (asyncua; certificates with cryptography, a newer
       one than Ubuntu's python3-cryptography): from PyPI, skipped by rosdep. -->
  <exec_depend>asyncua</exec_depend>
  <exec_depend>cryptography</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
