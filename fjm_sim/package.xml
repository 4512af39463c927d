<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fjm_sim</name>
  <version>0.1.0</version>
  <description>Flexible-joint manipulator plant (eq. 7), encoder model and the real-time sim node.</description>
  <maintainer email="fjm@example.org">fjm developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>fjm_description</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
