"""emdjax.data"""
