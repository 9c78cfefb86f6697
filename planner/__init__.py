import hwysim  # noqa: F401  (first: torch's OpenMP runtime loads with a short spin, hwysim/torch_openmp.py)
