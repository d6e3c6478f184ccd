# geometry_msgs/msg/Twist.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# This expresses velocity in free space broken into its linear and angular parts.

Vector3  linear
Vector3  angular
