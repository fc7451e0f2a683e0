<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>estimator</name>
  <version>0.1.0</version>
  <description>
    Quaternion indirect (error-state) Kalman filter for AUV attitude: subscribes to
    sensor_msgs/Imu and sensor_msgs/MagneticField, publishes geometry_msgs/PoseStamped and
    diagnostics, and replays rosbag2 bags offline through the same code path.
  </description>
  <maintainer email="estimator@example.com">estimator maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <!-- /tf with publish_tf: true (the node refuses it with a clear error without tf2_msgs) -->
  <exec_depend>tf2_msgs</exec_depend>
  <!-- launch/attitude_estimator.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- the estimator command (replay, compare, tune, simulate): bags, plots, progress bars.
       rosbags has no Debian package: its rosdep key installs it with pip. -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
