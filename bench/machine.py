"""What the machine was doing while a benchmark ran: load average and hypervisor steal.

This development machine is a 2-vCPU Firecracker VM.  When the host runs
other guests, a vCPU is descheduled for a while ("steal" in ``/proc/stat``):
a kernel whose two threads each need 12 ms then takes 22 ms in that round,
with nothing else running in the guest.  So a median can measure the host's
load, not the code.  Every benchmark row records the steal share of the CPU
time that passed during the timed region, beside the load average, and the
minimum round is the one least touched by it.

Usage::

    snap = machine.snapshot()
    ...timed region...
    info = machine.since(snap)   # {"loadavg_before": [...], "loadavg_after": [...], "steal_pct": 3.1, ...}
"""

from __future__ import annotations

import os

__all__ = ["snapshot", "since", "cpu_ticks"]


def cpu_ticks() -> dict | None:
    """Aggregate CPU ticks from ``/proc/stat`` (None where there is no such file)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    names = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    vals = [int(v) for v in fields[1 : 1 + len(names)]]
    vals += [0] * (len(names) - len(vals))
    return dict(zip(names, vals))


def snapshot() -> dict:
    """Load average and CPU ticks now."""
    return {"load": os.getloadavg(), "ticks": cpu_ticks()}


def since(snap: dict) -> dict:
    """Load averages before/after and the shares (percent) of steal and idle time since ``snap``.

    ``steal_pct`` is steal ticks over all ticks of every vCPU in the interval
    (100% would mean no vCPU ran at all); ``busy_pct`` is user + nice + system.
    Intervals shorter than a few ticks (10 ms each) give coarse shares.
    """
    out = {
        "loadavg_before": [round(v, 2) for v in snap["load"]],
        "loadavg_after": [round(v, 2) for v in os.getloadavg()],
    }
    t0, t1 = snap["ticks"], cpu_ticks()
    if t0 is None or t1 is None:
        return out
    d = {k: t1[k] - t0[k] for k in t0}
    total = sum(d.values())
    if total <= 0:
        return out
    out["steal_pct"] = round(100.0 * d["steal"] / total, 1)
    out["busy_pct"] = round(100.0 * (d["user"] + d["nice"] + d["system"]) / total, 1)
    out["ticks"] = total
    return out
