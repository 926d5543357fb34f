"""HyPlan's networks (paper Sect. III-B): NavPPO as TensorDict modules."""

from hyplan.models.navppo import (
    MCDropout,
    NavPPO,
    NavPPOConfig,
    NavPPOModules,
    NodeEvaluation,
    build_x_in,
    make_navppo,
)

__all__ = [
    "MCDropout",
    "NavPPO",
    "NavPPOConfig",
    "NavPPOModules",
    "NodeEvaluation",
    "build_x_in",
    "make_navppo",
]
