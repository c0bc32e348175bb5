"""The executor's ROS-free control: segment state machine, ruckig smoothing, plan validation."""
