"""float64 everywhere: the method interpolates to 1e-9 and inverts flows to 1e-12. Imported first by every
subpackage that computes with JAX, so that no array of diffeocal's is ever made in float32."""

import jax

jax.config.update("jax_enable_x64", True)
