"""robustloc: active bearing-only source localisation.

Subpackages: ``robustloc.graphs`` (pure maths), ``robustloc.bridges`` (wire formats),
``robustloc.sim`` (SITL rover, Monte Carlo), ``robustloc.service`` (the daemon).
"""

__version__ = "0.1.0"
