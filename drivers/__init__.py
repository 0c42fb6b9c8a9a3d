"""Device layer of omm3d: camera, Z-stage and illumination, their simulated twins, and the instrument simulator.

Nothing here knows about HTTP; the service composes these devices into an :class:`~drivers.instrument.Instrument`.
"""
