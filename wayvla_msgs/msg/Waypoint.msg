# One waypoint w_i = (q_i, g_i, d_i) of a plan (paper eq. 1).
float64[] q                # target joint configuration, rad, ordered as the plan's joint_names
bool[] gripper_closed      # commanded gripper state, one per arm (true = closed), unitless
uint8 duration             # number of control steps to reach q (1..32), steps
