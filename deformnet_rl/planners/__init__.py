"""Planners and MPC policies."""
from deformnet_rl.planners.advantage import RewardToGo
from deformnet_rl.planners.icem import ICEMPlanner, colored_noise
from deformnet_rl.planners.mpc import DeformNetMPCPolicy

__all__ = ["DeformNetMPCPolicy", "ICEMPlanner", "RewardToGo", "colored_noise"]
