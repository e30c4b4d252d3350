"""The closed loop as a ROS 2 system: the main job, run reports, end-to-end benchmark."""
