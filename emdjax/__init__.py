"""emdjax: the EM*D net for multi-step cloth manipulation planning, in JAX.

Arnold & Yamazaki, "Fast and Flexible Multi-Step Cloth Manipulation Planning Using an
Encode-Manipulate-Decode Network (EM*D Net)", Frontiers in Neurorobotics 13:22, 2019.
"""

from emdjax import configs, rng
from emdjax.configs import experiment

__version__ = "0.1.0"
__all__ = ["configs", "experiment", "rng", "__version__"]
