"""Bringup compositions: the co-located runner (planner and executor nodes in one process sharing one model)."""
