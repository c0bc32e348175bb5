"""ROS helpers shared by the wayvla nodes: typed parameters, QoS profiles, message conversions, node runner."""
