<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tank_bringup_scripts</name>
  <version>0.1.0</version>
  <description>Scenario runner, reference publisher, recorder and report scripts for the tank MPC stack.</description>
  <maintainer email="maintainers@example.org">Tank MPC maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-psutil</exec_depend>
  <exec_depend>cryptography</exec_depend>
  <exec_depend>tank_plant</exec_depend>
  <exec_depend>tank_estimator</exec_depend>
  <exec_depend>tank_mpc</exec_depend>

  <!-- From PyPI, by requirements-ros.txt (README, "With a real ROS 2 Jazzy install").
       None of them has a rosdep key in rosdistro's rosdep/python.yaml, so rosdep must
       skip them: the README's rosdep command names each in its skip-keys option.
       rosbags reads and writes the bags; mcap and mcap-ros2-support (the MCAP library
       of Foxglove and its ROS 2 decoder) read them as Foxglove and PlotJuggler do. -->
  <exec_depend>rosbags</exec_depend>
  <exec_depend>mcap</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- The identification (identification.py) builds its least squares with CasADi. -->
  <exec_depend>casadi-pip</exec_depend>
  <!-- The campaigns (tank_bringup_scripts.campaign): the Dask engine, Parquet, the progress bar. -->
  <exec_depend>dask</exec_depend>
  <exec_depend>distributed</exec_depend>
  <exec_depend>pyarrow</exec_depend>
  <exec_depend>tqdm</exec_depend>
  <!-- The live view (tank_bringup_scripts.live): the official Foxglove SDK's WebSocket server. -->
  <exec_depend>foxglove-sdk</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
