"""ROS-free MuJoCo emulation of the dual AR5-5 robot: MJCF model, tasks with success checks, scripted experts,
kinematics, real-time stepping, bag I/O, the rollout runner, demo and layout generation."""
