"""Recording readers and message decoders (ROS1 bags, ROS2 bags, MCAP)."""
