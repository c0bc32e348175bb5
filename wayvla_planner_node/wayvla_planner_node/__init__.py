"""Planner node: decodes waypoint plans (Block-AR / Token-AR) on request and publishes them."""
