<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>trunk_system</name>
  <version>0.1.0</version>
  <description>The closed loop as a ROS 2 system: the main job (simulator, shape estimator and controller as separate processes, recorded and reported), node sets for a real setup, run reports, the README's parameter tables and figures, and the benchmarks and evaluations.</description>
  <maintainer email="trunk-maintainers@example.org">trunk workspace maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>trunk_tools</exec_depend>
  <exec_depend>trunk_kinematics</exec_depend>
  <exec_depend>trunk_controller</exec_depend>
  <exec_depend>trunk_sim</exec_depend>
  <exec_depend>trunk_vision</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
