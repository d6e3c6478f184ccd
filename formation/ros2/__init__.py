"""ROS 2 over the formation's Zenoh bus (docs/ros2.md): the messages (rosbags, CDR), a ROS 2
node as rmw_zenoh lays it out, the car-side ROS 2 view of a run, a car's ROS 2 robot body, and a
simulated robot. The protocol itself (keys, attachments, graph tokens) is `bus.rmw_zenoh`.

Importing anything here loads rosbags' type store: the car process imports it only when a car
speaks ROS 2 (the ``ros2`` extra)."""
