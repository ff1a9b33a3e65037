"""Flax models of geoadapt-jax: the multi-headed padded-point place-recognition network."""

from geoadapt_jax.models.config import ModelConfig
from geoadapt_jax.models.net import (
    ENCODER,
    GLOBAL_HEAD,
    LOCAL_DECODER,
    PlaceRecognitionNet,
    embed,
    init_model,
)

__all__ = ["ModelConfig", "PlaceRecognitionNet", "init_model", "embed", "ENCODER", "GLOBAL_HEAD", "LOCAL_DECODER"]
