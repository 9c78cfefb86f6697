"""torch_threads: torch's thread count for a block, then the count and MKL's own per-call thread choice back.

torch.set_num_threads also turns MKL's dynamic adjustment off; the small planner trains slower pinned
(planner/torch_threads.py). Each check runs in a fresh process: the state is process-wide.
"""

import json
import subprocess
import sys

import pytest
import torch

from planner import torch_threads as module

PROBE = """
import ctypes, json, os, torch
from planner.torch_threads import torch_threads
lib = ctypes.CDLL(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))
dynamic = lambda: lib.mkl_serv_get_dynamic()
start = (torch.get_num_threads(), dynamic())
with torch_threads(1):
    inside = (torch.get_num_threads(), dynamic())
after = (torch.get_num_threads(), dynamic())
torch.set_num_threads(start[0])
pinned = dynamic()
print(json.dumps([start, inside, after, pinned]))
"""


def _has_mkl_service() -> bool:
    lib = module._torch_mkl()
    return lib is not None and hasattr(lib, "mkl_serv_get_dynamic")


@pytest.mark.skipif(not _has_mkl_service(), reason="this torch build carries no MKL service functions")
def test_the_block_sets_the_count_and_afterwards_gives_back_count_and_mkl_dynamic():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True).stdout
    start, inside, after, pinned = (tuple(v) if isinstance(v, list) else v for v in json.loads(out))
    threads = start[0]
    assert start[1] == 1  # a fresh process: MKL adjusts its threads itself
    assert inside == (1, 0)  # torch.set_num_threads pins MKL (why the module exists)
    assert after == (threads, 1)
    assert pinned == 0  # a bare set_num_threads leaves it pinned: what torch_threads undoes


def test_the_count_comes_back_even_when_the_block_raises():
    before = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with module.torch_threads(1):
            assert torch.get_num_threads() == 1
            raise RuntimeError("inside")
    assert torch.get_num_threads() == before


def test_restoring_is_a_no_op_without_mkl(monkeypatch):
    monkeypatch.setattr(module, "_torch_mkl", lambda: None)
    assert module.restore_mkl_thread_choice() is False
