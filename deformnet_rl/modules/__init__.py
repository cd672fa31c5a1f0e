"""DeformNet modules: PointNet encoder, conditional NeRF and its renderer, RSSM parts, a multi-view CNN."""
from deformnet_rl.modules.multiview_cnn import MultiViewCNNEncoder
from deformnet_rl.modules.nerf import ConditionalNeRF, ConditionalNeRFConfig, PositionalEncoding
from deformnet_rl.modules.pointnet import PointNetEncoder, PointNetEncoderConfig
from deformnet_rl.modules.rendering import NeRFRenderer, RenderingConfig, render_image, render_rays
from deformnet_rl.modules.rssm import (
    CategoricalRSSMPrior,
    EmbeddingPredictor,
    GoalConditionedRewardPredictor,
    RSSMPosteriorV3,
)

__all__ = [
    "CategoricalRSSMPrior",
    "ConditionalNeRF",
    "ConditionalNeRFConfig",
    "EmbeddingPredictor",
    "GoalConditionedRewardPredictor",
    "MultiViewCNNEncoder",
    "NeRFRenderer",
    "PointNetEncoder",
    "PointNetEncoderConfig",
    "PositionalEncoding",
    "RSSMPosteriorV3",
    "RenderingConfig",
    "render_image",
    "render_rays",
]
