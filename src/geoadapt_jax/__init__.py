"""geoadapt-jax: GeoAdapt self-supervised test-time adaptation for LiDAR place recognition, in JAX."""

__version__ = "0.1.0"
