<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wayvla_bringup</name>
  <version>0.1.0</version>
  <description>Bringup compositions: the co-located runner (planner and executor nodes in one process sharing one model).</description>
  <maintainer email="dev@wayvla.invalid">wayvla developers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>wayvla_core</depend>
  <depend>wayvla_ros</depend>
  <depend>wayvla_planner_node</depend>
  <depend>wayvla_executor_node</depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
