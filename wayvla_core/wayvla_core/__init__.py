"""ROS-free core of wayvla: robot profiles, waypoint extraction, tokenizer, models, decoders, flow
matching, NGM, training, metrics, checkpoint I/O.
"""
