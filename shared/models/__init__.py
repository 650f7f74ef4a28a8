"""APR models in plain torch: a backbone (features) and per-scene regression heads."""

from shared.models.apr import APR, PoseNet, PoseTransformer, build_model

__all__ = ["APR", "PoseNet", "PoseTransformer", "build_model"]
