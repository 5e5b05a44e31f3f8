"""lpvjax: linear-parameter-varying battery models from cycler data.

Importing this package enables float64 in JAX (``jax_enable_x64``) for the
whole process; see :mod:`lpvjax._x64`.
"""

from . import _x64 as _x64  # noqa: F401  (must run before anything touches jax arrays)

__version__ = "0.1.0"
