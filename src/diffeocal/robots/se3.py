"""What the spatial models share besides geometry: telling a user's construction from JAX's rebuilds.

The rotations, rpy angles, screws and pose conversions live in :mod:`diffeocal.core.so3`; they are named
here too for the modules above that import them from this one.
"""

from __future__ import annotations

import jax
import numpy as np

# The command line, compare and the estimators' base import these from here (they are the lead's files).
from diffeocal.core.so3 import (np_apply_frame, np_point_to_pose, np_pose_errors, np_pose_to_point,  # noqa: F401
                                np_rotation_errors_deg, np_transform_to_pose)


def is_construction(primary, ndim: int) -> bool:
    """Whether ``__post_init__`` runs for a user's construction rather than one of JAX's rebuilds.

    JAX rebuilds models with other leaves: None (``tree_map`` inside ``jacfwd``), stacked basis vectors
    and Jacobians (``jacfwd`` with respect to the model: leaves of shape ``(k, *shape)``), abstract
    values. Those must pass through untouched: filling defaults would change the tree structure, and
    shape checks would reject them.
    """
    return isinstance(primary, (jax.Array, np.ndarray, list, tuple)) and np.ndim(primary) == ndim
