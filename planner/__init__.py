import hwysim  # noqa: F401  (first: torch's OpenMP runtime loads with a passive wait policy, hwysim/cpu.py)
