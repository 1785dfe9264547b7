"""numba's threading layer, chosen once for every parallel kernel of the package.

The TBB that pip installs beside numba is too old for it (a NumbaWarning at every first parallel
call); OpenMP is present wherever torch is, so it comes first. numba chooses the layer at the first
parallel call, so importing this module before then (every module with parallel kernels does) is
enough.
"""

import numba as nb

nb.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
