<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>trunk_vision</name>
  <version>0.1.0</version>
  <description>Shape of a continuum robot from one fixed camera: ArUco plate detection with subpixel edge refinement, homography estimation and decomposition, joint extraction, joint least-squares refinement; the shape_estimator node.</description>
  <maintainer email="trunk-maintainers@example.org">trunk workspace maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>trunk_kinematics</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>trunk_sim</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
