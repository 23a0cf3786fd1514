"""emdjax.model: the EM*D network (encoder, manipulation module, decoder) as pure functions."""

from emdjax.model import emd, layers
from emdjax.model.config import ModelConfig

__all__ = ["ModelConfig", "emd", "layers"]
