"""Traced programs stored on disk (``wsts_jax.program_cache``, issue 35): a program exported by one process is run
by the next without tracing, with the same results; another key, another argument shape or another source makes
another file; without a compilation cache, for a program that cannot be exported and for a file that does not load,
the plain function runs (the last two said once)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wsts_jax import program_cache
from wsts_jax.program_cache import StoredProgram


@pytest.fixture
def cache_dir(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    yield tmp_path / "jax" / program_cache.SUBDIR
    jax.config.update("jax_compilation_cache_dir", before)


def make_fn(traces: list):
    def fn(params, carry):  # a pytree in (dict, tuple), a pytree out (dict of a tuple)
        traces.append(1)
        x, n = carry
        return {"next": (jnp.tanh(params["w"] @ x + params["b"]), n + 1)}

    return jax.jit(fn)


ARGS = ({"w": jnp.arange(9.0).reshape(3, 3) / 10, "b": jnp.ones(3)}, (jnp.array([0.1, -0.2, 0.3]), jnp.int32(4)))


def assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype


def test_a_stored_program_runs_in_the_next_process_without_tracing(cache_dir):
    traces: list = []
    plain = make_fn([])(*ARGS)
    first = StoredProgram("toy", make_fn(traces), key="k1")
    out = first(*ARGS)
    assert len(traces) == 1 and len(os.listdir(cache_dir)) == 1
    assert_same(out, plain)
    assert_same(first(*ARGS), plain) and len(traces) == 1  # the same signature: the program in memory

    # "the next process": a new StoredProgram of the same key finds the file and traces nothing
    again_traces: list = []
    again = StoredProgram("toy", make_fn(again_traces), key="k1")
    assert_same(again(*ARGS), plain)
    assert again_traces == [] and len(os.listdir(cache_dir)) == 1

    # another key, another argument shape: other files, each traced once
    StoredProgram("toy", make_fn(traces), key="k2")(*ARGS)
    longer = ({"w": jnp.eye(4), "b": jnp.zeros(4)}, (jnp.ones(4), jnp.int32(0)))
    StoredProgram("toy", make_fn(traces), key="k1")(*longer)
    assert len(traces) == 3 and len(os.listdir(cache_dir)) == 3


def test_the_source_digest_is_part_of_the_file_name(cache_dir, monkeypatch):
    program = StoredProgram("toy", make_fn([]), key="k")
    signature = "sig"
    before = program.path(signature, str(cache_dir))
    monkeypatch.setattr(program_cache, "source_digest", lambda: "edited source")
    assert program.path(signature, str(cache_dir)) != before


def test_without_a_compilation_cache_the_plain_function_runs(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        traces: list = []
        assert_same(StoredProgram("toy", make_fn(traces), key="k")(*ARGS), make_fn([])(*ARGS))
        assert len(traces) == 1
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_program_that_cannot_be_exported_runs_plainly_and_says_so(cache_dir):
    def with_callback(x):
        return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)

    lines: list = []
    program = StoredProgram("callback", jax.jit(with_callback), key="k", log=lines.append)
    np.testing.assert_array_equal(program(jnp.arange(3.0)), [0.0, 2.0, 4.0])
    assert len(lines) == 1 and "not exported" in lines[0]
    assert not cache_dir.exists() or os.listdir(cache_dir) == []


def test_a_file_that_does_not_load_is_exported_again(cache_dir):
    StoredProgram("toy", make_fn([]), key="k")(*ARGS)
    (path,) = [cache_dir / n for n in os.listdir(cache_dir)]
    path.write_bytes(b"cut short")
    lines: list = []
    traces: list = []
    assert_same(StoredProgram("toy", make_fn(traces), key="k", log=lines.append)(*ARGS), make_fn([])(*ARGS))
    assert len(traces) == 1 and "not readable" in lines[0]
    traces.clear()  # the file written again is read by the next one
    StoredProgram("toy", make_fn(traces), key="k")(*ARGS)
    assert traces == []
