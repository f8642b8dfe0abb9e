"""robograft: move a robot's controller onto another body.

Importing the package imports nothing heavy: `robograft --help` and `robograft ps` start fast.
Its Gymnasium environments (robograft/PioneerNav-v0, robograft/NaoNav-v0) register when
robograft.envs is imported (`gymnasium.make("robograft.envs:robograft/NaoNav-v0")` does it
itself), or through the `gymnasium.envs` entry point in pyproject.toml.
"""
