cmake_minimum_required(VERSION 3.8)
project(muscle_naf_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(nav_msgs REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/MuscleExcitation.msg"
  "msg/StepFeedback.msg"
  "msg/EpisodeSummary.msg"
  "msg/MuscleLayout.msg"
  "msg/SkeletonBody.msg"
  "msg/SkeletonJoint.msg"
  "msg/SkeletonPathPoint.msg"
  "msg/SkeletonMuscle.msg"
  "msg/SkeletonModel.msg"
  "srv/ResetEpisode.srv"
  "action/TrackTrajectory.action"
  DEPENDENCIES std_msgs geometry_msgs nav_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
