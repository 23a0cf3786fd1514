"""emdjax.optim: update rules (the Manhattan sign merge for training; iRprop- for planning)."""

from emdjax.optim import manhattan

__all__ = ["manhattan"]
