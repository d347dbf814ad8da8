"""ROS 2 nodes around the core: thin translation of messages and parameters to core calls."""
