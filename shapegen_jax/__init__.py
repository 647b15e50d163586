"""shapegen_jax."""
