# tf2_msgs/msg/TFMessage.msg from github.com/ros2/geometry2 (branch jazzy, commit 646342c6164e),
# unchanged below this header. BSD 3-Clause License: see tests/ros2_msgs/README.md.
geometry_msgs/TransformStamped[] transforms
