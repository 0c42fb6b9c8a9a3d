"""``omm3d serve`` keeps freed memory for reuse (service.server.keep_freed_memory): a child process per case,
since the allocator's thresholds are process-wide."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from test_api_support import REPO

# Page faults while a 32 MiB block is allocated, written and freed five times over, after once before. Without the
# setting glibc maps each such block anew: at least one fault per page, >= 16 even with 2 MiB pages (measured
# here: 528 a round). With it the block comes back from the heap already mapped: measured 0.
PROBE = """
import resource, sys
import numpy as np
from service.server import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "kept" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = np.ones(32 << 20, np.uint8); del block
before = faults()
for _ in range(5):
    block = np.ones(32 << 20, np.uint8); del block
print(applied, (faults() - before) / 5)
"""
BLOCK_PAGES_AT_2MIB = 16


def _probe(mode: str, **env: str) -> tuple[str, float]:
    done = subprocess.run([sys.executable, "-c", PROBE, mode], cwd=REPO, capture_output=True, text=True, timeout=60,
                          env={**{k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}, **env})
    assert done.returncode == 0, done.stderr
    applied, faults = done.stdout.split()
    return applied, float(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_frames_are_reused_without_new_page_faults():
    assert _probe("plain")[1] >= BLOCK_PAGES_AT_2MIB
    applied, faults = _probe("kept")
    assert applied == "True" and faults < 1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_glibc_settings_in_the_environment_are_left_alone():
    applied, faults = _probe("kept", MALLOC_TRIM_THRESHOLD_="65536")
    assert applied == "False" and faults >= BLOCK_PAGES_AT_2MIB
