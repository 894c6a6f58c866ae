<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>lapd_model</name>
  <version>0.1.0</version>
  <description>Shared laser-cladding process model and parameters for lapd.</description>
  <maintainer email="maintainers@lapd.dev">lapd maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- casadi is not in rosdep for Jazzy; it is installed from PyPI (requirements.txt). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
