"""Every Zenoh key expression bpicert uses, in one place (ACLs in deploy/ depend on it).

All keys live under ``bpicert/<namespace>/``. Control messages are versioned JSON;
results are Arrow IPC (docs/service.md §2, §3). Who may touch what (deploy/zenoh ACLs):

====================  ===========  =====================================  ================
key (after prefix)    kind         payload                                roles
====================  ===========  =====================================  ================
coord/submit          queryable    JSON submit {spec text}                operator
coord/cancel          queryable    JSON {job_id}                          operator
coord/status          queryable    JSON {job_id?}                         operator
coord/lease           queryable    JSON {worker_id, max_units, have}      worker
coord/renew           queryable    JSON {worker_id, lease_ids}            worker
coord/done            queryable    JSON units-done / job-done / -failed   service (aggregator)
coord/release         queryable    JSON {lease_id, error?} hand back      worker
agg/result            queryable    Arrow IPC + JSON header of its units   worker
events/<job_id>       pub/sub      JSON progress events (schema 2)        operator (sub)
events/<job_id>/cells pub/sub      JSON per-cell progress (aggregator)    operator (sub)
work                  pub/sub      JSON wake-up: units became available   worker (sub)
workers/<worker_id>   liveliness   —                                      worker (declare)
alive/<role>/<id>     liveliness   — (coordinator, aggregator presence)   service (declare)
====================  ===========  =====================================  ================
"""


from __future__ import annotations

import re

__all__ = ["Keys", "validate_namespace"]

_NS = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def validate_namespace(ns: str) -> str:
    from bpicert.shared.errors import SpecError

    if not _NS.match(ns):
        raise SpecError("--namespace", ns, "1–64 characters of letters, digits, '_' or '-'")
    return ns


class Keys:
    """Key expressions for one namespace."""

    def __init__(self, namespace: str = "default") -> None:
        self.namespace = validate_namespace(namespace)
        self.prefix = f"bpicert/{namespace}"

    @property
    def submit(self) -> str:
        return f"{self.prefix}/coord/submit"

    @property
    def cancel(self) -> str:
        return f"{self.prefix}/coord/cancel"

    @property
    def status(self) -> str:
        return f"{self.prefix}/coord/status"

    @property
    def lease(self) -> str:
        return f"{self.prefix}/coord/lease"

    @property
    def renew(self) -> str:
        return f"{self.prefix}/coord/renew"

    @property
    def done(self) -> str:
        return f"{self.prefix}/coord/done"

    @property
    def release(self) -> str:
        return f"{self.prefix}/coord/release"

    @property
    def result(self) -> str:
        return f"{self.prefix}/agg/result"

    @property
    def work(self) -> str:
        return f"{self.prefix}/work"

    def events(self, job_id: str = "*") -> str:
        return f"{self.prefix}/events/{job_id}"

    def cell_events(self, job_id: str = "*") -> str:
        return f"{self.prefix}/events/{job_id}/cells"

    def worker_token(self, worker_id: str = "*") -> str:
        return f"{self.prefix}/workers/{worker_id}"

    def service_token(self, role: str = "*", ident: str = "*") -> str:
        return f"{self.prefix}/alive/{role}/{ident}"
