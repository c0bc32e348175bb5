# A decoded waypoint plan P = (w_1 .. w_K), K <= M = 7 (paper eq. 1).
std_msgs/Header header               # stamp = time of the observation the plan was decoded from, s since epoch
uint64 request_id                    # id of the PlanRequest this answers, unitless
string[] joint_names                 # order of Waypoint.q, names of the robot's joints
string[] gripper_names               # order of Waypoint.gripper_closed, names of the gripper joints
Waypoint[] waypoints                 # executable waypoints, at most 7
bool ends_plan                       # a d = 0 (end-of-plan) block was decoded after the waypoints
string decoder                       # "block_ar" or "token_ar"
uint32 backbone_passes               # serial backbone forward passes, prefill included, passes
builtin_interfaces/Time request_received   # planner clock when the request arrived, s
builtin_interfaces/Time decode_start        # planner clock when decoding began, s
builtin_interfaces/Time decode_end          # planner clock when decoding finished, s
float32 injected_delay_ms            # artificial latency added after decoding (latency-injection studies), ms
