# std_msgs/msg/Header.msg from github.com/ros2/common_interfaces (branch jazzy, commit 5283bd97b335),
# unchanged below this header. Apache License 2.0: see tests/ros2_msgs/README.md.
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
