# Ask the planner for a new plan from the latest observation.
std_msgs/Header header       # stamp = time the request was sent, s since epoch
uint64 request_id            # monotonically increasing id chosen by the requester, unitless
string instruction           # language instruction; empty = use the latest /wayvla/instruction
