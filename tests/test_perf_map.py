"""hwysim.benchmarks.perf_map: perf's names for numba's machine code."""
from numba import njit

from hwysim.benchmarks.perf_map import compiled_functions, short_name, write_perf_map


def test_short_names_of_numba_symbols():
    assert short_name("_ZN6hwysim9neighbors6resortB3v18B36c8tJTIeFIjx") == "hwysim.neighbors.resort"
    assert short_name("_ZN7cpython6hwysim4step8step_envB3v36") == "cpython.hwysim.step.step_env"
    assert short_name("cfunc._ZN6hwysim4step8move_allB3v60") == "cfunc.hwysim.step.move_all"
    assert short_name("_ZN13_3cdynamic_3e36__numba_parfor_gufunc_0x7f22415f0ed0B3v") == \
        "<dynamic>.__numba_parfor_gufunc_0x7f22415f0ed0"
    assert short_name("memset") == "memset"


def test_the_map_names_a_function_compiled_in_process(tmp_path):
    @njit  # no cache: compiled here, so numba keeps its module and names
    def triple_sum(a, b):
        return 3 * (a + b)

    assert triple_sum(1, 2) == 9
    functions = compiled_functions([triple_sum])
    names = [name for _, name in functions]
    assert any(name.endswith("triple_sum") for name in names), names
    path = tmp_path / "perf-1.map"
    write_perf_map(functions, str(path))
    lines = path.read_text().splitlines()
    assert len(lines) == len(functions)
    starts = []
    for line in lines:
        start, size, name = line.split(" ", 2)
        starts.append(int(start, 16))
        assert int(size, 16) > 0 and name
    assert starts == sorted(starts)
