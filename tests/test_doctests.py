"""The doctests of ``bpicert.shared`` run and pass.

The modules import as ``bpicert.shared.*`` (``shared/`` is mapped onto that name), so pytest's
``--doctest-modules`` on the ``shared/`` directory would import them under the wrong name;
``doctest.testmod`` on each imported module is used instead.
"""

from __future__ import annotations

import doctest
import importlib
import io
import pkgutil

import pytest

import bpicert.shared

MODULES = sorted(m.name for m in pkgutil.walk_packages(bpicert.shared.__path__,
                                                          "bpicert.shared."))


@pytest.mark.parametrize("name", MODULES)
def test_doctests_pass(name: str) -> None:
    module = importlib.import_module(name)
    out = io.StringIO()
    runner = doctest.DocTestRunner()
    for test in doctest.DocTestFinder().find(module, name):
        runner.run(test, out=out.write)
    assert runner.failures == 0, out.getvalue()


def test_the_examples_are_found() -> None:
    # a finder that silently found nothing would pass every module above
    with_examples = {
        name
        for name in MODULES
        if any(t.examples for t in doctest.DocTestFinder().find(importlib.import_module(name)))
    }
    assert {
        "bpicert.shared.units",
        "bpicert.shared.paper",
        "bpicert.shared.sim.contract",
        "bpicert.shared.mc.verdict",
        "bpicert.shared.lmi.bisect",
    } <= with_examples
