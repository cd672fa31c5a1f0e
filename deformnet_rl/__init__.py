"""deformnet-rl: DeformNet world models of deformable objects as TorchRL components.

Layers (each importable on its own):

* :mod:`deformnet_rl.metrics` -- CD, EMD, SIoU, D2CD between point sets;
* :mod:`deformnet_rl.cameras` -- OpenCV pinhole maths (unprojection, rays);
* :mod:`deformnet_rl.transforms` -- TorchRL transforms, e.g. multi-view RGB-D to a colored point cloud;
* :mod:`deformnet_rl.modules` -- PointNet encoder, conditional NeRF, RSSM parts;
* :mod:`deformnet_rl.objectives` -- TorchRL loss modules;
* :mod:`deformnet_rl.world_model` -- the latent model env any TorchRL planner plans on;
* :mod:`deformnet_rl.planners` -- iCEM with a gradient step, MPC policy;
* :mod:`deformnet_rl.ensemble` -- planning on several world models at once (worst or mean return).
* :mod:`deformnet_rl.seeding` -- per-episode seeds for the generators TorchRL's ``set_seed`` does not reach.

The library never imports a simulator; the task suite lives in ``deformnet_envs``.
"""
__version__ = "0.1.0"
