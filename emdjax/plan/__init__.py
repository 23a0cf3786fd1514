"""emdjax.plan"""
