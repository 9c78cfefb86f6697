"""keep_freed_memory: applied where malloc is glibc's (this Linux), a no-op elsewhere."""

import subprocess
import sys

from planner import cpu_memory


def test_it_applies_on_glibc_linux_in_a_process_of_its_own():
    code = "from planner.cpu_memory import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    expected = "True" if sys.platform.startswith("linux") else "False"
    assert out.stdout.strip() == expected


def test_it_is_a_no_op_off_linux(monkeypatch):
    monkeypatch.setattr(cpu_memory.sys, "platform", "darwin")
    assert cpu_memory.keep_freed_memory() is False
