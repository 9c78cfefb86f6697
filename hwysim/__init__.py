from hwysim.torch_openmp import preload_torch_openmp

preload_torch_openmp()  # before numba's OpenMP layer loads: torch's OpenMP runtime spins only briefly (hwysim/torch_openmp.py)
