"""``--keep-memory`` / ``rsadapt.utils.keep_freed_memory``: glibc keeps freed blocks for reuse."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rsadapt.errors import RsadaptError
from rsadapt.utils import keep_memory_requested

PROBE = """
import json, resource, sys
import torch
from rsadapt.utils import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
def touch():
    t = torch.empty(64 * 2**20, dtype=torch.float32)  # 256 MB: above glibc's 32 MB mmap limit
    t.fill_(1.0)
    return float(t[-1])
for _ in range(4):  # steady state: an aligned request does not always fit the block just freed, so a
    touch()        # few blocks are laid out before they are reused in turn
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
touch()
print(json.dumps({"applied": applied, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _faults(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_freed_large_block_is_reused_without_page_faults_when_kept():
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's allocator only")
    default, kept = _faults("default"), _faults("keep")
    if kept["applied"] is False:
        pytest.skip("the C library is not glibc")
    pages = 256 * 2**20 // 4096
    assert default["faults"] > pages // 2, default  # a fresh mapping: every page faulted in again
    assert kept["faults"] < pages // 50, kept  # the same block, reused


@pytest.mark.parametrize("value, expected", [("", False), ("0", False), ("no", False), ("1", True), ("TRUE", True)])
def test_keep_memory_env_values(monkeypatch, value, expected):
    monkeypatch.setenv("RSADAPT_KEEP_MEMORY", value)
    assert keep_memory_requested() is expected


def test_bad_keep_memory_env_is_one_line_error_from_the_cli(monkeypatch):
    monkeypatch.setenv("RSADAPT_KEEP_MEMORY", "maybe")
    with pytest.raises(RsadaptError, match="RSADAPT_KEEP_MEMORY='maybe'"):
        keep_memory_requested()
    import os

    done = subprocess.run([sys.executable, "-m", "rsadapt", "models"], capture_output=True, text=True,
                          env={**os.environ, "RSADAPT_KEEP_MEMORY": "maybe"})
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["rsadapt: error: RSADAPT_KEEP_MEMORY='maybe' must be 1/0, true/false, yes/no"]
    ok = subprocess.run([sys.executable, "-m", "rsadapt", "--keep-memory", "models"], capture_output=True, text=True)
    assert ok.returncode == 0 and "dsmnet" in ok.stdout
