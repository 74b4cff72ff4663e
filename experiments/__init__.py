"""Experiments: runs minds (jaxrecon) in worlds (sims); the ``jaxrecon`` command line."""
