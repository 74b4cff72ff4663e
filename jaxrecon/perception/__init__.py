"""Perception: pure JAX kernels on fixed, padded shapes, and the belief they maintain."""
