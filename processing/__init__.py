"""Measurement algorithms on numpy arrays and torch tensors.

This package imports nothing else of omm3d, so a scientist can use it alone: ``from processing.sff import
shape_from_focus``.

Z-sweep metrology (docs/processing.md): ``processing.sff`` (dense shape from focus, batch or slice by slice with
``FocusAccumulator``), ``processing.eff`` (edge from focus, on a stack or on the same accumulator),
``processing.focus`` (focus measures), ``processing.guided`` (guided filter), ``processing.export`` (TIFF, PNG,
PLY). Heights are in µm, invalid points NaN.
"""
