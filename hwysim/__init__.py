from hwysim.cpu import preload_torch_openmp

preload_torch_openmp()  # before numba's OpenMP layer loads: torch's OpenMP runtime spins only briefly (hwysim/cpu.py)
