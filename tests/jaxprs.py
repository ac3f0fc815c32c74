"""Walking a traced program, for tests that check what was traced (kernels launched, loops' unroll)."""

from __future__ import annotations

from collections.abc import Iterator


def all_eqns(jaxpr) -> Iterator:
    """Every equation of ``jaxpr`` (a ``Jaxpr`` or ``ClosedJaxpr``) and of the jaxprs in its equations' params
    (loop bodies, kernels), depth first, each before the ones inside it."""
    for eqn in getattr(jaxpr, "jaxpr", jaxpr).eqns:
        yield eqn
        for param in eqn.params.values():
            for inner in param if isinstance(param, tuple) else (param,):
                inner = getattr(inner, "jaxpr", inner)
                if hasattr(inner, "eqns"):
                    yield from all_eqns(inner)
