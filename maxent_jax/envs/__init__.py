"""Environments that build maxent_jax MDPs.

``gridworld`` (the function) is exported here; every environment is also a submodule imported by
name: ``maxent_jax.envs.gridworlds``, ``.objectworld``, ``.binaryworld``, ``.intersection``,
``.highway`` (highway-env, the ``highway`` extra) and ``.toy_text`` (gymnasium, the ``envs`` extra).
"""

import sys

from maxent_jax.envs import gridworlds
from maxent_jax.envs.gridworlds import gridworld

# The grid-world module was once named like its function, which this package's attribute
# ``gridworld`` holds; the old module path still imports (``from maxent_jax.envs.gridworld import
# grid_coordinates``), without rebinding that attribute to the module.
sys.modules.setdefault(__name__ + ".gridworld", gridworlds)

__all__ = ["gridworld", "gridworlds"]
