# Published by the executor when a plan fails validation and is not executed.
std_msgs/Header header       # stamp = time of rejection, s since epoch
uint64 request_id            # request id carried by the rejected plan, unitless
string reason                # human-readable reason
