"""What the machine did meanwhile: the share of CPU time the VM's host took (steal), quoted beside every
timing so a reader can tell a slow plan from a busy host."""

from __future__ import annotations

from dataclasses import dataclass


def _cpu_times() -> tuple[int, ...]:
    """The machine's cumulative CPU times (`/proc/stat`: user nice system idle iowait irq softirq steal)."""
    try:
        with open("/proc/stat") as stat:
            return tuple(int(v) for v in stat.readline().split()[1:9])
    except OSError:  # not Linux: no steal to report
        return (0,) * 8


@dataclass(frozen=True)
class CpuWatch:
    """CPU times at a start; `steal()` is the host's share of the time spent since."""

    start: tuple[int, ...]

    @classmethod
    def started(cls) -> CpuWatch:
        return cls(_cpu_times())

    def steal(self) -> float:
        spent = [b - a for a, b in zip(self.start, _cpu_times(), strict=True)]
        return spent[7] / sum(spent) if sum(spent) else 0.0
