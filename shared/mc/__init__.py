"""Monte Carlo certification: job specs, envelopes, units of work, verdicts, certificates.

The pipeline is a set of pure functions (:mod:`bpicert.shared.mc.pipeline`)::

    parse_spec / load_spec  →  JobSpec          (TOML in field units, validated)
    plan_units(spec)        →  [Unit]           (cell × fidelity × controller × chunk, LMI batches)
    compute_unit(spec, id)  →  pyarrow.Table    (pure; any process, same table)
    merge_units(spec, {id: table}) → Certificate (order-independent)
    write_certificate / read_certificate        (Parquet + job.toml + manifest.json, atomic;
                                                 read back only after every check,
                                                 docs/certificate.md §7)

Modules: :mod:`.spec`, :mod:`.envelope`, :mod:`.sampling`, :mod:`.criteria`,
:mod:`.verdict`, :mod:`.lmicells`, :mod:`.work`, :mod:`.merge`, :mod:`.certificate`,
:mod:`.schema`, :mod:`.manifest`, :mod:`.consistency`, :mod:`.verify`, :mod:`.pipeline`
(the facade); the report lives in :mod:`bpicert.shared.report`.
"""

__all__ = [
    "Certificate",
    "JobSpec",
    "Unit",
    "compute_unit",
    "load_spec",
    "merge_units",
    "parse_spec",
    "plan_units",
    "read_certificate",
    "run_local",
    "tables_equal",
    "write_certificate",
]


def __getattr__(name: str) -> object:
    # the facade's names on first use: importing a submodule (the coordinator and every
    # CLI command parse specs with .spec) must not import pyarrow and the whole pipeline
    if name in __all__:
        from bpicert.shared.mc import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
