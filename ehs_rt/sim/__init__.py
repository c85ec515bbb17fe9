"""Offline closed-loop simulation: the same plant and controller kernels as the loop."""
