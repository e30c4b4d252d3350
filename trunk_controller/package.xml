<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>trunk_controller</name>
  <version>0.1.0</version>
  <description>Task-space setpoint regulation of a continuum robot's tip (paper Section 4): the pseudoinverse law with a singular-value-filtered inverse that escapes the straight-pose singularity, curvature and velocity limits, posture and obstacle-clearance subtasks in the null space; and the controller node with an input watchdog.</description>
  <maintainer email="trunk-maintainers@example.org">trunk workspace maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>trunk_kinematics</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
