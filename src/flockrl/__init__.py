"""flockrl: batched multi-agent RL for UAV flocking (MATD3 and MADDPG, per-agent prioritized replay)."""

import os as _os

# OpenMP's default passive wait puts torch's worker threads to sleep between the many small
# ops of an RL update; waking them costs milliseconds here (a 2-thread MATD3 update took
# ~400 ms instead of ~20 ms, benchmarks/update_throughput.py). Active waiting avoids it. It only
# takes effect when flockrl is imported before torch; set OMP_WAIT_POLICY yourself to override.
_os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")

from flockrl._malloc import tune_malloc as _tune_malloc

# freed update temporaries stay in the heap: no page faults on every update (flockrl._malloc)
MALLOC_TUNED = _tune_malloc()

__version__ = "0.1.0"
