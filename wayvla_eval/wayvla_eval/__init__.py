"""ROS-free evaluation in simulation: closed-loop success, the faithfulness study (S, B, U), plan accuracy."""
