"""Running a command as a child process with a fault injected, for the fault and bad-input tests.

- a full disk: ``file_size_limit`` caps every file the child writes (RLIMIT_FSIZE; Python
  ignores SIGXFSZ, so an over-limit write fails with EFBIG where a full disk fails with ENOSPC);
- an unwritable folder for root too: ``obey_permissions`` drops CAP_DAC_OVERRIDE and
  CAP_DAC_READ_SEARCH from the child's capability bounding set, so file modes apply to it.

``run`` starts ``python -m MODULE ...`` as its console script would (the ``unwritable`` fixture in
tests/conftest.py gives a mode-0555 folder such a child cannot write).
"""

from __future__ import annotations

import ctypes
import os
import resource
import subprocess
import sys

PR_CAPBSET_DROP = 24
CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH = 1, 2
ENV = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}


def file_size_limit(nbytes: int):
    """preexec_fn: no file the child writes may grow past ``nbytes`` (a full disk)."""
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return apply


def obey_permissions() -> None:
    """preexec_fn: make root subject to file modes, like any other user (no-op for others)."""
    if os.geteuid() != 0:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH):
        if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def run(args: list[str], preexec=None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          timeout=timeout, env=ENV, preexec_fn=preexec)
