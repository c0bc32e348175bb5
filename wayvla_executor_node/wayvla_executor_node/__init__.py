"""Executor node: 30 Hz control loop running the NGM flow-matching expert with ruckig smoothing and
receding-horizon replanning.
"""
