"""emdjax.train"""
