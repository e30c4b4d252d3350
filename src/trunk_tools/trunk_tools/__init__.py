"""
trunk_tools: the system tooling of the workspace (record, replay, run, launch).

Modules
-------
bagio: message types by name, QoS to and from rosbag2 metadata, message definitions.
recorder: a rosbag2 recorder (raw subscriptions, MCAP, metadata version 9).
player: a rosbag2 player (raw bytes, recorded timing, remaps, /clock).
launch: process supervision for node sets (the stand-in for launch files).
run: a ``ros2 run``-style runner over the ament index.

Only ``recorder`` and ``player`` import rclpy; ``launch`` and ``run`` need no ROS.
"""
