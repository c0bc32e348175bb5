<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wayvla_sim</name>
  <version>0.1.0</version>
  <description>ROS-free MuJoCo emulation of the dual AR5-5 robot: MJCF model, tasks with success checks, scripted experts, kinematics, real-time stepping, bag I/O, the rollout runner, demo and layout generation.</description>
  <maintainer email="dev@wayvla.invalid">wayvla developers</maintainer>
  <license>Apache-2.0</license>

  <depend>wayvla_core</depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
