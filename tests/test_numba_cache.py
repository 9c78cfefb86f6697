"""The numba cache folder keyed on the sources (hwysim/numba_cache.py): an edit to a kernel that another file's
kernel calls is compiled again, which numba's own per-file check misses."""
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from hwysim.numba_cache import cache_folder, prune, source_key

RUNNER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from hwysim.numba_cache import configure
    configure([Path(sys.argv[1]) / "kpkg"])
    sys.path.insert(0, sys.argv[1])
    import kpkg.b
    print(kpkg.b.g())
""")


def write_package(root: Path, f_returns: int) -> None:
    """kpkg.a.f returns f_returns; kpkg.b.g (another file) returns f() + 10; both cached."""
    package = root / "kpkg"
    package.mkdir(exist_ok=True)
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text(f"from numba import njit\n\n@njit(cache=True)\ndef f():\n    return {f_returns}\n")
    (package / "b.py").write_text("from numba import njit\nfrom kpkg.a import f\n\n@njit(cache=True)\n"
                                  "def g():\n    return f() + 10\n")


def run_g(root: Path, base: Path) -> int:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(base)}
    out = subprocess.run([sys.executable, "-c", RUNNER, str(root)], env=env, capture_output=True, text=True,
                         check=True)
    return int(out.stdout.split()[-1])


def test_a_callee_edited_in_another_file_is_compiled_again(tmp_path):
    write_package(tmp_path, 1)
    base = tmp_path / "cache"
    assert run_g(tmp_path, base) == 11
    assert run_g(tmp_path, base) == 11  # from the cache
    assert any(base.rglob("*.nbi"))
    write_package(tmp_path, 2)  # only a.py changes; b.py's cached g inlined the old f
    assert run_g(tmp_path, base) == 12


def test_the_key_follows_contents_not_file_times(tmp_path):
    write_package(tmp_path, 1)
    roots = [tmp_path / "kpkg"]
    key = source_key(roots)
    os.utime(tmp_path / "kpkg" / "a.py", (time.time() + 100, time.time() + 100))
    assert source_key(roots) == key
    write_package(tmp_path, 2)
    assert source_key(roots) != key
    (tmp_path / "kpkg" / "sub").mkdir()
    key2 = source_key(roots)
    (tmp_path / "kpkg" / "sub" / "c.py").write_text("x = 1\n")
    assert source_key(roots) != key2
    assert len(key) == 16 and int(key, 16) >= 0


def test_the_folder_nests_under_a_given_base_once(tmp_path):
    assert cache_folder("0123456789abcdef", str(tmp_path)) == tmp_path / "0123456789abcdef"
    inherited = tmp_path / "0123456789abcdef"
    assert cache_folder("0123456789abcdef", str(inherited)) == inherited  # a child process keeps its parent's
    assert cache_folder("0123456789abcdef", None).name == "0123456789abcdef"


def test_configure_sets_the_variable_children_inherit(tmp_path):
    """In a child process (configure changes this process's numba configuration)."""
    write_package(tmp_path, 1)
    code = textwrap.dedent(f"""
        import os
        from pathlib import Path
        from hwysim.numba_cache import configure
        first = configure([Path({str(tmp_path)!r}) / "kpkg"])
        assert os.environ["NUMBA_CACHE_DIR"] == str(first) and first.is_dir()
        assert configure([Path({str(tmp_path)!r}) / "kpkg"]) == first  # again, as a child would: the same
        print(first)
    """)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "base")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    folder = Path(out.stdout.split()[-1])
    assert folder.name == source_key([tmp_path / "kpkg"])
    assert folder.parent.parent == tmp_path / "base"  # base / <key of the project's sources> / <this key>


def test_prune_removes_only_old_key_folders(tmp_path):
    old, recent, keep = (tmp_path / k for k in ("aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbb", "cccccccccccccccc"))
    other = tmp_path / "not-a-key"
    for folder in (old, recent, keep, other):
        folder.mkdir()
    long_ago = time.time() - 40 * 86400
    for folder in (old, keep, other):
        os.utime(folder, (long_ago, long_ago))
    assert prune(tmp_path, keep) == [old]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bbbbbbbbbbbbbbbb", "cccccccccccccccc", "not-a-key"]


def test_importing_hwysim_points_numba_at_the_keyed_folder():
    from hwysim.numba_cache import package_roots

    key = source_key(package_roots())
    assert Path(os.environ["NUMBA_CACHE_DIR"]).name == key
    assert {p.name for p in package_roots()} == {"hwysim", "expert", "planner", "viz"}
