<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tank_mpc</name>
  <version>0.1.0</version>
  <description>Nonlinear (CasADi) and linear (OSQP) MPC of the conical tank level and the controller node.</description>
  <maintainer email="maintainers@example.org">Tank MPC maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>tank_plant</exec_depend>

  <!-- From PyPI, by requirements-ros.txt (README, "With a real ROS 2 Jazzy install").
       casadi-pip is the rosdep key of rosdistro's rosdep/python.yaml. osqp has no rosdep
       key (neither python3-osqp-pip nor osqp-pip exists), so rosdep must skip it: the
       README's rosdep command names it in its skip-keys option. -->
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>osqp</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
