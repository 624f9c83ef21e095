"""wh0-jax: the Wh0 / VITRA dexterous-manipulation policy in JAX/Flax. Importing it has no side effects."""

__version__ = "0.1.0"
