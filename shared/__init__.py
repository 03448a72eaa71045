"""bpicert.shared — the pure domain library.

Units, plant models, controllers, batched LFM/HFM simulators, metrics, LMI certificates,
envelopes, job specs and the certificate schema. numpy/scipy/cvxpy/pyarrow only: nothing
here imports zenoh or :mod:`bpicert.services`. Heavy modules are imported by their users,
not here, so ``import bpicert.shared`` stays cheap.
"""

from bpicert.shared.errors import (
    BpicertError,
    ModelError,
    SchemaError,
    SolverFailure,
    SpecError,
    SpecErrors,
    TransportError,
)

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "BpicertError",
    "ModelError",
    "SchemaError",
    "SolverFailure",
    "SpecError",
    "SpecErrors",
    "TransportError",
]
