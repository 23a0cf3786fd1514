"""emdjax.model"""
