from hwysim.numba_cache import configure as _configure_numba_cache
from hwysim.torch_openmp import preload_torch_openmp

_configure_numba_cache()  # before any kernel is defined: the cache folder of these sources (hwysim/numba_cache.py)
preload_torch_openmp()  # before numba's OpenMP layer loads: torch's OpenMP runtime spins only briefly (hwysim/torch_openmp.py)
