<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>trunk_tools</name>
  <version>0.1.0</version>
  <description>System tooling of the trunk workspace: a rosbag2 recorder and player (MCAP, raw bytes), a ros2 run-style runner over the ament index, process supervision for node sets, and the workspace's DDS settings (Fast DDS profile).</description>
  <maintainer email="trunk-maintainers@example.org">trunk workspace maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
