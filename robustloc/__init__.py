"""robustloc: active bearing-only source localisation.

Subpackages: ``robustloc.graphs`` (pure maths), ``robustloc.bridges`` (wire formats),
``robustloc.sim`` (SITL rover, Monte Carlo), ``robustloc.service`` (the daemon).

Importing robustloc limits BLAS to one thread unless the environment says otherwise
(``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS``): every matrix
here is small (at most about 100 x 100), and BLAS threads only contend with the other
work; on a loaded 2-core machine an 80 x 80 ``eigh`` took 35 ms with OpenBLAS's threads
and 1.6 ms without. Before numpy loads, the environment variables do it; after, the
already-loaded BLAS is limited through ``threadpoolctl``.
"""

import os as _os

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_CHOSEN = any(v in _os.environ for v in _BLAS_VARS)     # the user's choice wins
for _var in _BLAS_VARS:
    _os.environ.setdefault(_var, "1")
if not _CHOSEN:
    try:
        from threadpoolctl import threadpool_limits as _limits
    except ImportError:   # pragma: no cover - a dependency; without it only the variables act
        pass
    else:
        _limits(1, user_api="blas")

__version__ = "0.1.0"
