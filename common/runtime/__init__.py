"""The runtime part of ``common``: the only code here that touches time, the scheduler and telemetry I/O.

- ``clock``: ``RealtimeClock`` (absolute deadlines on CLOCK_MONOTONIC, ``clock_nanosleep(TIMER_ABSTIME)``),
  ``LockstepClock`` (same interface, no sleeping), ``realtime_setup`` (SCHED_FIFO, /dev/cpu_dma_latency,
  mlockall; failures become warnings), ``gc_freeze_after_setup`` and the ``bare_loop_misses`` benchmark.
- ``recorder``: ``Recorder`` (preallocated, allocation-free per-tick buffer) and ``RerunSink`` (batched
  ``send_columns`` to a viewer or an .rrd file; never raises into the control loop) and ``TelemetryProcess``
  (the same ``record`` API over a shared-memory ring that a child process sends to Rerun).
- ``ticklog``: the per-process tick log (checksummed chunks; ``read_log``, ``TickLogTail``,
  ``python -m common.runtime.ticklog``).

``recorder`` imports rerun lazily (inside ``RerunSink``), so importing this package stays cheap.
"""

from common.runtime.clock import (
    LockstepClock,
    RealtimeClock,
    bare_loop_misses,
    gc_collect_young,
    gc_freeze_after_setup,
    realtime_setup,
    realtime_teardown,
    set_timer_slack,
)
from common.runtime.recorder import Recorder, RerunSink, TelemetryProcess

__all__ = [
    "LockstepClock",
    "RealtimeClock",
    "Recorder",
    "RerunSink",
    "TelemetryProcess",
    "bare_loop_misses",
    "gc_collect_young",
    "gc_freeze_after_setup",
    "realtime_setup",
    "realtime_teardown",
    "set_timer_slack",
]
