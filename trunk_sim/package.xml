<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>trunk_sim</name>
  <version>0.1.0</version>
  <description>The simulated Clemson Elephant Trunk and its fixed camera: a robot that integrates joint velocity commands within its limits, a renderer of the trunk, its ArUco plates and obstacles, and a simulator node with real-time and lockstep clocks.</description>
  <maintainer email="trunk-maintainers@example.org">trunk workspace maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>trunk_kinematics</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
