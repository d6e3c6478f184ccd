# geometry_msgs/msg/Vector3.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
