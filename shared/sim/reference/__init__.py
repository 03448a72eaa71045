"""Independent reference integrators, for tests and benchmarks only.

- :mod:`.lfm` — ``reference_lfm``: scipy ``solve_ivp`` method of steps (with event-located
  saturation switches), tight tolerances;
- :mod:`.hfm` — ``reference_hfm``: a plain fixed-step RK4 of all five HFM states.

They share no numerics with the fast simulators (only the control law of
:mod:`bpicert.shared.sim.controllers`), so agreement is evidence, not a tautology.
"""
