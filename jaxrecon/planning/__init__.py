"""Planning: belief collision checking, IK, motions, placements, info-gain sensing, primitives."""
