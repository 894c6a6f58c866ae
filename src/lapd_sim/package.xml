<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lapd_sim</name>
  <version>0.1.0</version>
  <description>Offline closed-loop simulation, scenarios, metrics and figures for lapd.</description>
  <maintainer email="maintainers@lapd.dev">lapd maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>lapd_model</exec_depend>
  <exec_depend>lapd_nmpc</exec_depend>
  <exec_depend>lapd_ancillary</exec_depend>
  <exec_depend>lapd_plant</exec_depend>
  <exec_depend>lapd_supervisor</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <exec_depend>lapd_msgs_py</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
