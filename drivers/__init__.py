"""Implementations of :mod:`ehs_rt.hal` over CAN (frame codec, python-can backends, sim node).

Filled by the CAN hardware-abstraction work; the offline simulation does not need it.
"""
