"""DeformNet TorchRL loss modules."""
from deformnet_rl.objectives.cd_alignment import ChamferAlignmentLoss
from deformnet_rl.objectives.dynamics_loss import DeformNetDynamicsLoss
from deformnet_rl.objectives.nerf_loss import NeRFLoss

__all__ = ["ChamferAlignmentLoss", "DeformNetDynamicsLoss", "NeRFLoss"]
