"""The plant and its secant series: what the controllers and the LMI certificates are about.

- :mod:`.series` — the secant series sec β = Σ s_n β^{2n} behind the bilinear model and the
  BPI compensator (exact Euler numbers);
- :mod:`.plant` — the nonlinear kinematic model, its virtual-control form, the linearised
  model and the Carleman bilinear model (ẋ = Ax + (B + Σ x_i M_i) u).

Nothing here simulates a closed loop (that is :mod:`bpicert.shared.sim`) or knows about
certificates.
"""
