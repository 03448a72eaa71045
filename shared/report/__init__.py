"""Presentation: figures of single runs and the report of a certificate.

- :mod:`.figures` — one trajectory (any fidelity) and experiment E1 as PNG;
- :mod:`.summary` — a certificate's summary numbers, verdict maps, worst counterexamples
  and ``summary.md``.

matplotlib is imported inside the functions (Agg backend), so importing these is cheap.
"""
