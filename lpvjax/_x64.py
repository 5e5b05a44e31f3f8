"""Turn on float64 in JAX before any array is created.

lpvjax computes in float64 throughout: the subspace steps (Gram matrices,
Cholesky factors, SVDs) lose too many digits in float32.  Importing
``lpvjax`` therefore sets ``jax_enable_x64 = True`` globally, for the whole
process, as the first thing it does.
"""

import jax

jax.config.update("jax_enable_x64", True)
