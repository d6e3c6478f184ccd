# geometry_msgs/msg/Transform.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# This represents the transform between two coordinate frames in free space.

Vector3 translation
Quaternion rotation
