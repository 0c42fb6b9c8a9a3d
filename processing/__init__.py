"""Measurement algorithms on numpy arrays and torch tensors.

This package imports nothing else of omm3d, so a scientist can use it alone: ``from processing.sff import
shape_from_focus``.
"""
