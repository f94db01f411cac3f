"""Keep torch's idle OpenMP workers from spinning on the cores Taichi's CPU kernels run on.

torch's CPU operators run on libgomp's thread team. After every parallel operator the idle
workers busy-wait ``GOMP_SPINCOUNT`` times (300,000 by default: milliseconds on Xeons, whose
``pause`` instruction takes ~140 cycles) before they sleep. A Taichi CPU kernel launched in
that window, as in any training step that mixes the two, shares its cores with spinning
threads: on a 2-core machine the composite's forward + backward on the small benchmark size
took 11.8–13.4 ms (medians of three runs) at the default and 7.7–10.1 ms at 10,000 spins,
while the torch twin's own time stayed within noise (8.2–9.5 and 7.9–9.8 ms;
``benchmarks/RESULTS.md ## kernels``). The wait policy's extremes bracket it: best of 40
interleaved calls, 13.1 ms (twin 9.0) with ``OMP_WAIT_POLICY=ACTIVE``, 7.9 ms (twin 10.6) with
``PASSIVE``. A whole fit does not show it: ``benchmarks/fit.py --scene synthetic:easy:small --ref
view000 --steps 150 --holdout test`` optimised in 30.6 / 36.3 s with this policy and 33.8 / 31.1 s
without (two runs each, alternating), within noise; where a fit step spends its time was not
profiled.

libgomp reads its settings once, when it is loaded (``import torch``), so the policy can only
be set before that: importing this module runs :func:`limit_idle_spinning`, and it is the first
import of ``nvos_kernels`` (and so of ``nvos``); it does nothing when torch is already loaded or
the user chose a policy.
"""

from __future__ import annotations

import os
import sys

#: Spins before an idle libgomp worker sleeps, where the user set neither variable below.
SPIN_COUNT = "10000"

#: The user's own OpenMP wait settings, always respected.
USER_SETTINGS = ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")


def limit_idle_spinning() -> bool:
    """Set ``GOMP_SPINCOUNT`` for this process if torch is not loaded yet; True if it was set."""
    if "torch" in sys.modules or any(name in os.environ for name in USER_SETTINGS):
        return False
    os.environ["GOMP_SPINCOUNT"] = SPIN_COUNT
    return True


limit_idle_spinning()
