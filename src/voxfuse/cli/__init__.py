"""Command-line interface: one module per command, assembled in :mod:`voxfuse.cli.main`.

``voxfuse view`` runs with OpenMP's passive wait policy (idle threads sleep at once instead of
spinning) unless ``OMP_WAIT_POLICY`` is already set. torch and numba read it when their OpenMP
runtime loads, which :mod:`voxfuse.cli.main`'s imports do, so it is decided here, before them.
Measured (docs/benchmarks.md, viewer section): the viewer's render thread shares the cores with the
web server and a browser, and spinning threads starved them; fitting, on the other hand, ran 16 %
slower with the passive policy (lego 100x100, 1500 iterations), so every other command keeps
OpenMP's default.
"""

import os
import sys

PASSIVE_WAIT_COMMANDS = ("view",)

if sys.argv[1:2] and sys.argv[1] in PASSIVE_WAIT_COMMANDS:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
