<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wayvla_executor_node</name>
  <version>0.1.0</version>
  <description>Executor node: 30 Hz control loop running the NGM flow-matching expert with ruckig smoothing and receding-horizon replanning.</description>
  <maintainer email="dev@wayvla.invalid">wayvla developers</maintainer>
  <license>Apache-2.0</license>

  <depend>rclpy</depend>
  <depend>std_msgs</depend>
  <depend>std_srvs</depend>
  <depend>sensor_msgs</depend>
  <depend>trajectory_msgs</depend>
  <depend>wayvla_msgs</depend>
  <depend>wayvla_core</depend>
  <depend>wayvla_ros</depend>


  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
