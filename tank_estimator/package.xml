<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tank_estimator</name>
  <version>0.1.0</version>
  <description>Offset-free estimation of level and inflow disturbance (EKF for the nonlinear, KF for the linear design model) and its node.</description>
  <maintainer email="maintainers@example.org">Tank MPC maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>tank_plant</exec_depend>

  <!-- From PyPI, by requirements-ros.txt; casadi-pip is the rosdep key of rosdistro's
       rosdep/python.yaml (see tank_plant/package.xml). -->
  <exec_depend>casadi-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
