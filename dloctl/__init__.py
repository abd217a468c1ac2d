"""dloctl: closed-loop shape control of deformable linear objects with the static Cosserat rod model.

Importing the package points numba's kernel cache at a per-user directory (``dloctl._cache``) before any
dloctl module imports numba: compiled kernels are never written inside the installed package.
"""

from dloctl._cache import configure_numba_cache

__version__ = "0.1.0"
__all__ = ["__version__", "configure_numba_cache"]

configure_numba_cache()
