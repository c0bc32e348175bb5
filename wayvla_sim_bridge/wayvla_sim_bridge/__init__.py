"""MuJoCo emulation of the dual AR5-5 robot: MJCF, tasks with success checks, scripted demonstrations,
and the bridge node.
"""
