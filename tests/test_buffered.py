"""BufferedFunction (toolbox/buffered.py): the same numbers as a plain CasADi call, refused misuse."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from toolbox.buffered import BufferedFunction


def test_same_numbers_as_a_plain_call_in_column_major_order():
    X, p = ca.MX.sym("X", 3, 4), ca.MX.sym("p", 2)
    fn = ca.Function("f", [X, p], [ca.sin(X) * p[0] + p[1], ca.sum2(X)])
    call = BufferedFunction(fn)
    rng = np.random.default_rng(0)
    for _ in range(3):       # repeated calls reuse the buffers
        A, b = rng.normal(size=(3, 4)), rng.normal(size=2)
        out, row_sums = call(A.ravel(order="F"), b)
        np.testing.assert_array_equal(out.reshape(4, 3).T, np.asarray(fn(A, b)[0]))
        np.testing.assert_array_equal(row_sums, np.asarray(fn(A, b)[1]).ravel())


def test_scalar_and_empty_arguments():
    x, e = ca.MX.sym("x"), ca.MX.sym("e", 0)
    call = BufferedFunction(ca.Function("g", [x, e], [2 * x]))
    assert call(1.5, np.zeros(0))[0][0] == 3.0


def test_misuse_is_refused():
    x = ca.MX.sym("x", ca.Sparsity.diag(3))
    with pytest.raises(ValueError, match="sparse"):
        BufferedFunction(ca.Function("s", [x], [x]))
    y = ca.MX.sym("y", 2)
    call = BufferedFunction(ca.Function("h", [y], [y]))
    with pytest.raises(ValueError, match="takes 1 arguments"):
        call(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError):
        call(np.zeros(3))              # wrong length: numpy refuses the copy


def test_threads_do_not_share_arguments_or_results():
    # A simulator cached per process is shared by the threads of a Dask worker: each thread must
    # get its own buffers, or one thread's call overwrites another's arguments and results.
    import threading
    x = ca.MX.sym("x", 50)
    call = BufferedFunction(ca.Function("f", [x], [ca.cumsum(ca.sin(x))]))
    errors = []

    def worker(seed):
        rng = np.random.default_rng(seed)
        for _ in range(300):
            value = rng.normal(size=50)
            out = call(value)[0].copy()
            if not np.array_equal(out, np.cumsum(np.sin(value))):
                errors.append(seed)
                return

    import sys
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)      # switch threads often: shared buffers then fail every time
    try:
        threads = [threading.Thread(target=worker, args=(seed,)) for seed in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert errors == []
    assert call.inputs[0].shape == (50,)      # the calling thread's own arrays
