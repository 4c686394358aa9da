"""The shell: one module per service, each a thin Zenoh wrapper around a core component.

Services receive their bus and clock (``build(cfg, bus, clock)``), so every one runs in tests
on the in-memory bus and a manual clock, and for real on Zenoh.
"""
