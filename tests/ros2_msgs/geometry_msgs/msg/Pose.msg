# geometry_msgs/msg/Pose.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
