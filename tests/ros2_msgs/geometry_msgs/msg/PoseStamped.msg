# geometry_msgs/msg/PoseStamped.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
Pose pose
