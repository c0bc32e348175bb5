"""Robot descriptions (plain numbers, no sim or ROS imports). ``dual_ar5_5`` is the paper's dual-arm robot."""

from wayvla_core.robots import dual_ar5_5

__all__ = ["dual_ar5_5"]
