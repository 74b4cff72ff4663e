"""Perception: pure JAX kernels on fixed, padded shapes, and the belief they maintain.

    from jaxrecon.perception import PerceptionConfig, init_belief, perceive

    belief = init_belief(PerceptionConfig.for_shelf(env.shelf))
    belief = perceive(belief, env.observe())

Modules: :mod:`occlusion` (workspace voxels), :mod:`tsdf` (object models), :mod:`order`
(image-cue occlusion order, statuses, ODG), :mod:`volumes` (conservative and optimistic
volumes, occlusion spaces), :mod:`update` (one step), :mod:`belief` (state and settings).
"""

from jaxrecon.perception.belief import Belief, PerceptionConfig, init_belief, with_unobserved
from jaxrecon.perception.update import grasp_offset, perceive

__all__ = ["Belief", "PerceptionConfig", "grasp_offset", "init_belief", "perceive", "with_unobserved"]
