"""What the spatial models share besides geometry: telling a user's construction from JAX's rebuilds.

The rotations, rpy angles, screws and pose conversions live in :mod:`diffeocal.core.so3`.
"""

from __future__ import annotations

import jax
import numpy as np


def is_construction(primary, ndim: int) -> bool:
    """Whether ``__post_init__`` runs for a user's construction rather than one of JAX's rebuilds.

    JAX rebuilds models with other leaves: None (``tree_map`` inside ``jacfwd``), stacked basis vectors
    and Jacobians (``jacfwd`` with respect to the model: leaves of shape ``(k, *shape)``), abstract
    values. Those must pass through untouched: filling defaults would change the tree structure, and
    shape checks would reject them.
    """
    return isinstance(primary, (jax.Array, np.ndarray, list, tuple)) and np.ndim(primary) == ndim
