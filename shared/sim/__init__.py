"""Closed-loop simulation: the batched simulator contract, the control law, LFM and HFM.

- :mod:`.contract` — :class:`~.contract.Batch` (per-sample parameters), ``SimOptions``,
  ``SimResult`` and the fidelity registry (``simulate("lfm" | "hfm", batch, options)``);
- :mod:`.controllers` — the PI/BPI law applied to a batch (one definition, numpy);
- :mod:`.lfm` / :mod:`.lfm_kernels` — the low-fidelity delay simulator and its numba kernels;
- :mod:`.hfm` / :mod:`.hfm_kernels` — the drilling-cycle simulator and its numba kernels;
- :mod:`.metrics` — settling, overshoot, IAE, errors and saturation per trajectory;
- :mod:`.reference` — independent, slow integrators that the tests and benchmarks hold the
  fast simulators against (never used by a certificate).

Imports only :mod:`bpicert.shared.model` and the primitives; never ``mc`` or ``lmi``.
"""
