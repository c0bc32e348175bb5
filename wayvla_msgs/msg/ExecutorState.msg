# Executor status, published at the control rate (30 Hz).
string PHASE_MOVING=moving
string PHASE_WAITING_PLAN=waiting_plan
string PHASE_WAITING_EXPERT=waiting_expert
string PHASE_HOLDING=holding
string PHASE_IDLE=idle
std_msgs/Header header           # stamp = control tick time, s since epoch
string phase                     # one of the PHASE_* constants
string hold_reason               # why the executor holds (stale_joint_states, planner_timeout, nan_action, disabled, ...); empty otherwise
uint64 request_id                # request id of the plan in execution (0 = none), unitless
uint32 waypoint_index            # index of the waypoint being executed in that plan, unitless
uint32 segment_tick              # control ticks already executed in the current segment, ticks
float32 expert_latency_ms        # expert latency of the segment in progress (prefix + denoising), ms
bool lookahead                   # the segment's expert was started ahead of the segment boundary
uint64 plans_rejected            # plans rejected by validation since start, count
uint64 holds                     # transitions into holding since start, count
uint64 commands_sent             # joint commands published since start, count
