"""emdjax.sim"""
