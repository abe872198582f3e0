"""DCMM: generate and edit character motion through a Deep Compact Motion Manifold."""
__version__ = "0.1.0"
