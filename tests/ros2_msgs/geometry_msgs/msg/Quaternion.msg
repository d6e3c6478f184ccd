# geometry_msgs/msg/Quaternion.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
