"""pentapede.matmul_precision: a function traced at a precision keeps it inside any program;
None leaves the caller's precision."""

import jax
import jax.numpy as jnp

from pentapede import matmul_precision

HIGHEST = (jax.lax.Precision.HIGHEST,) * 2  # a dot_general's (lhs, rhs) precision


def square(a):
    return a @ a


def _precisions(fn) -> list:
    """The precision of each dot_general in ``fn``'s jaxpr on a 3 x 3 matrix (None: unset)."""
    eqns = jax.make_jaxpr(fn)(jnp.ones((3, 3))).jaxpr.eqns
    return [e.params["precision"] for e in eqns if e.primitive.name == "dot_general"]


def test_traced_at_sets_the_dots_of_its_function_only():
    inner = matmul_precision.traced_at("highest", square)
    assert _precisions(lambda a: inner(a) @ a) == [HIGHEST, None]


def test_none_leaves_the_callers_precision():
    """Where a student saved before its config named a precision runs: at the caller's
    (JAX_DEFAULT_MATMUL_PRECISION's), not reset to JAX's default."""
    with jax.default_matmul_precision("highest"):  # the caller's
        assert _precisions(matmul_precision.traced_at(None, square)) == [HIGHEST]
        with matmul_precision.at(None):
            assert _precisions(square) == [HIGHEST]
