"""robustloc: active bearing-only source localisation.

Subpackages: ``robustloc.graphs`` (pure maths), ``robustloc.bridges`` (wire formats),
``robustloc.sim`` (SITL rover, Monte Carlo), ``robustloc.service`` (the daemon).

Importing robustloc before numpy limits BLAS to one thread (unless the environment sets
it): every matrix here is small (at most about 100 x 100), and BLAS threads only contend
with the other work; on a loaded 2-core machine an 80 x 80 ``eigh`` took 35 ms with
OpenBLAS's threads and 1.6 ms without. Imported after numpy, this has no effect.
"""

import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
