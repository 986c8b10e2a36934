"""Record bounds of Warp's deterministic atomics (`shot.deterministic`, docs/reliability.md).

In deterministic mode Warp rewrites each float atomic add into a record (destination, value)
in a temporary buffer, then sorts the records and adds them in thread order. One buffer per
atomic target and launch holds `launch size x records per thread` records (at least 1024),
the records per thread being the larger of the module option `deterministic_max_records` and
Warp's static count of the kernel's atomic sites. The buffer is shared by all the threads of
the launch (one counter), so it overflows only when the launch as a whole records more than
that. A record past the buffer is dropped; Warp checks for this after an eager launch and
raises, but never inside a CUDA graph, where the drop is silent and which records go depends
on the order the threads took their slots in.

An atomic site inside a loop over neighbours records once per neighbour, which the static
count does not see. Two kernels of the solvers have such sites:

* DFSPH's boundary reaction `B.force` (apply_pressure, compute_non_pressure_accel_laned): one
  record per boundary neighbour, up to `max_boundary_neighbors` per liquid slot, where the
  buffer holds one. A bound of that many records per slot was tried first (ninth session):
  correct, but in a CUDA graph Warp sorts the whole buffer after every launch (it cannot know
  the count there), 21.6 M records per pressure iteration at fig3_full's 450,000 slots:
  5.0 s per frame and 17.3 GB of GPU memory (H200). In deterministic mode the reactions add up
  in int64 fixed point instead (`dfsph.add_boundary_force`): integer atomics are exact in any
  order, so Warp leaves them alone (no records, no sort).
* the cloth contact corrections `dx` / `cnt` (vertex_contacts, edge_contacts): 4 records per
  responding pair and target; the candidates come from a BVH walk with no cap, so their bound
  here is an average over the launch (`CONTACT_RECORDS`), through `raise_record_bound`.

Without deterministic mode nothing changes (the option is not read, the reactions stay float).
"""

from __future__ import annotations

import warp as wp

CONTACT_RECORDS = 32
"""Records per thread and target of the cloth contact kernels in deterministic mode [count]:
8 responding pairs per node or edge on average over the whole launch (4 records each), where
Warp's static count (14) allows 3.5. The buffers cost 32 B x 32 per node and per edge of
each contact launch (about 60 MB per contact launch at fig3_full's 54,000 edges)."""


def is_deterministic(kernel) -> bool:
    """Is `kernel` (a `wp.Kernel`, or a Warp `Module`) compiled with deterministic atomics?"""
    mode = getattr(wp.config, "DeterministicMode", None)
    if mode is None:
        return False
    module = getattr(kernel, "module", kernel)
    return module.options.get("deterministic", mode.NOT_GUARANTEED) != mode.NOT_GUARANTEED


def raise_record_bound(kernel, records: int) -> int:
    """Make the deterministic atomic buffers of `kernel`'s module (a `wp.Kernel` or a Warp
    `Module`) hold at least `records` records per thread and target; a no-op unless the
    module is deterministic. Call before the module is loaded (a loaded one is rebuilt at its
    next launch). Returns the module's bound (0 when not deterministic)."""
    module = getattr(kernel, "module", kernel)
    if not is_deterministic(module):
        return 0
    have = int(module.options.get("deterministic_max_records", 0) or 0)
    if int(records) > have:
        wp.set_module_options({"deterministic_max_records": int(records)}, module=module)
        have = int(records)
    return have
