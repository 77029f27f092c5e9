"""Run ``synxray ARGV`` in a child process and measure it: exit code, stderr, peak RSS, wall time.

The refusal checks of the hostile-input tests: exit code 2, one line on stderr naming the
problem, no traceback, and the child's own peak resident memory and wall time under the stated
limits.  The peak is the child's ``VmHWM`` as it exits (it starts afresh at ``exec``); ``wait4``'s
``ru_maxrss`` is only the fallback for a child killed before it could say, since the kernel folds
in the memory of the process it was forked from.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass

#: Limits every refused CLI case must stay under.
RSS_LIMIT_MB = 1024
WALL_LIMIT_S = 10.0

_CODE = (
    "import atexit, os, sys\n"
    "def _hwm():\n"
    "    line = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')]\n"
    "    if line:\n"
    "        open(os.environ['SYNXRAY_TEST_HWM'], 'w').write(line[0].split()[1])\n"
    "atexit.register(_hwm)\n"
    "from synxray.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


@dataclass
class Child:
    rc: int
    out: str
    err: str
    rss_mb: float
    wall_s: float

    @property
    def lines(self) -> list[str]:
        """Stderr lines without the heartbeat ("... elapsed") lines a slow start prints."""
        return [ln for ln in self.err.splitlines() if ln.strip() and "elapsed" not in ln]


def run_cli(argv, cwd=None, timeout=60.0, env=None) -> Child:
    """``synxray ARGV`` in a child (killed after ``timeout`` s); stdout/stderr go through files."""
    hwm_dir = tempfile.mkdtemp(prefix="synxray-hwm-")
    hwm = os.path.join(hwm_dir, "vmhwm")
    full_env = {**os.environ, **(env or {}), "SYNXRAY_TEST_HWM": hwm}
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        t0 = time.monotonic()
        p = subprocess.Popen(
            [sys.executable, "-c", _CODE, *map(str, argv)], stdout=fo, stderr=fe, cwd=cwd, env=full_env
        )
        killer = threading.Timer(timeout, p.kill)
        killer.start()
        try:
            _, status, usage = os.wait4(p.pid, 0)
        finally:
            killer.cancel()
        wall = time.monotonic() - t0
        p.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read().decode(errors="replace"), fe.read().decode(errors="replace")
    try:
        with open(hwm) as fh:
            rss_mb = int(fh.read()) / 1024  # VmHWM is in kB
    except (OSError, ValueError):  # no /proc, or killed: the kernel's over-estimate
        rss_mb = usage.ru_maxrss / (2**20 if sys.platform == "darwin" else 1024)  # KiB on Linux, bytes on macOS
    finally:
        shutil.rmtree(hwm_dir, ignore_errors=True)
    return Child(p.returncode, out, err, rss_mb, wall)


def assert_refused(child: Child, *needles: str) -> str:
    """Exit code 2, one stderr line holding every needle, no traceback, RSS and time under the limits."""
    assert "Traceback" not in child.err, child.err[-2000:]
    assert child.rc == 2, f"exit {child.rc}; stderr: {child.err[-1000:]}"
    assert len(child.lines) == 1, child.lines
    line = child.lines[0]
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    print(f"[{child.wall_s:.2f} s, peak RSS {child.rss_mb:.0f} MiB] {line}")  # shown with pytest -s
    assert child.rss_mb < RSS_LIMIT_MB, f"peak RSS {child.rss_mb:.0f} MiB"
    assert child.wall_s < WALL_LIMIT_S, f"took {child.wall_s:.1f} s"
    return line


def tree(root) -> dict:
    """``{relative path: bytes}`` of every regular file under ``root`` (what "nothing written" compares)."""
    from pathlib import Path

    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
