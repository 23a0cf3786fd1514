"""emdjax.train: losses, the jitted training loop, checkpoints (the only orbax user).

Import the submodules directly (``from emdjax.train import trainer``): this package
is imported by ``emdjax.configs`` for ``TrainConfig``, so it imports nothing heavy.
"""
