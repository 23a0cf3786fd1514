"""emdjax.optim"""
