"""jaxstream.process: housekeeping for long-lived processes."""

from __future__ import annotations


def test_bound_mappings_clears_jax_caches_only_past_its_limit(monkeypatch):
    """`jaxstream.process.bound_mappings` drops JAX's compiled programs when the process holds
    more mappings than its limit, and leaves them otherwise."""
    import jax
    import jax.numpy as jnp

    from jaxstream import process

    assert process.mappings() > 0  # Linux: /proc/self/maps
    f = jax.jit(lambda x: x + 1)
    f(jnp.int32(1))
    assert f._cache_size() == 1
    assert not process.bound_mappings(limit=10**9) and f._cache_size() == 1
    assert process.bound_mappings(limit=0) and f._cache_size() == 0
