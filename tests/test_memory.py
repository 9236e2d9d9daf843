"""keep_freed_memory: the freed blocks of a forward pass stay in the heap, so the next pass faults few pages in."""

import os
import subprocess
import sys

import pytest

# A child runs a small conv net's forward pass on a batch six times and prints the minor page faults of the last
# five: by default every pass maps its activations afresh and faults their pages in.
CHILD = """
import resource, sys, torch
torch.set_num_threads(1)
if sys.argv[1] == "keep":
    from promptdrive.common.memory import keep_freed_memory
    assert keep_freed_memory()
net = torch.nn.Sequential(torch.nn.Conv2d(3, 16, 3, stride=2, padding=1), torch.nn.BatchNorm2d(16),
                          torch.nn.ReLU(), torch.nn.Conv2d(16, 32, 3, stride=2, padding=1))
x = torch.rand(16, 3, 160, 352)
with torch.no_grad():
    net(x)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        net(x)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", CHILD, mode], env=_clean_env(), capture_output=True, text=True,
                         check=True)
    return int(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_a_forward_pass_reuses_freed_blocks():
    pytest.importorskip("torch")
    default, kept = _faults("default"), _faults("keep")
    assert default > 4 * kept, (default, kept)  # measured 56,125 against 7,041 faults


def test_spawned_children_inherit_the_setting_and_a_users_own_wins():
    env = _clean_env() | {"MALLOC_TRIM_THRESHOLD_": "12345"}
    code = ("import os; from promptdrive.common.memory import keep_freed_memory; keep_freed_memory(); "
            "print(os.environ['MALLOC_TRIM_THRESHOLD_'], os.environ['MALLOC_MMAP_THRESHOLD_'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["12345", str(1 << 30)]
