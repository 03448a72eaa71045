"""bpicert.services — the processes: Zenoh wiring, coordinator, worker, aggregator, CLI.

Wires :mod:`bpicert.shared` to Eclipse Zenoh. Domain logic lives in ``bpicert.shared``.
"""
