# geometry_msgs/msg/Point.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# This contains the position of a point in free space
float64 x
float64 y
float64 z
