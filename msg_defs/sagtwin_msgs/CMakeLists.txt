cmake_minimum_required(VERSION 3.8)
project(sagtwin_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ControlledVariables.msg"
  "msg/ManipulatedVariables.msg"
  "msg/Setpoints.msg"
  "msg/Limits.msg"
  "msg/ProcessSample.msg"
  "msg/Forecast.msg"
  "msg/PredictionError.msg"
  "msg/DetectorStatus.msg"
  "msg/ModelInfo.msg"
  "msg/RetrainEvent.msg"
  "msg/SupervisorAdvice.msg"
  "srv/Retrain.srv"
  DEPENDENCIES std_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
