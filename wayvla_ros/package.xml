<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wayvla_ros</name>
  <version>0.1.0</version>
  <description>ROS helpers shared by the wayvla nodes: typed parameter declaration with validation, QoS profiles, message conversions.</description>
  <maintainer email="dev@wayvla.invalid">wayvla developers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>wayvla_msgs</depend>
  <depend>wayvla_core</depend>


  <exec_depend>domain_coordinator</exec_depend>  <!-- wayvla_ros.testing: private DDS domains for tests and benches -->
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
