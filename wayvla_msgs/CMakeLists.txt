cmake_minimum_required(VERSION 3.8)
project(wayvla_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Waypoint.msg"
  "msg/WaypointPlan.msg"
  "msg/PlanRequest.msg"
  "msg/ExecutorState.msg"
  "msg/PlanRejection.msg"
  "srv/ResetTask.srv"
  "srv/TaskStatus.srv"
  DEPENDENCIES std_msgs builtin_interfaces
)

# The .msg files are also installed as plain text so rosbags can register them.
ament_export_dependencies(rosidl_default_runtime)
ament_package()
