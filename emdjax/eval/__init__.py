"""emdjax.eval"""
