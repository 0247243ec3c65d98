"""The robot layer: a Pinocchio model with its chart x ↔ q (`robot`), the Lie-group maps of the chart
(`lie`), and the per-batch kinematics cache every transformation reads from (`kinematics`)."""

from pinvi.robot.robot import Robot, Tangent, builtin_robots, erd_share_dir, load_robot

__all__ = ["Robot", "Tangent", "builtin_robots", "erd_share_dir", "load_robot"]
