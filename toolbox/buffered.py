"""Calling a CasADi Function from Python without converting its arguments and results.

A plain call ``fn(a, b)`` converts each numpy argument to a CasADi DM and each result back
through a Python list: 50-150 us per call on the machines measured (docs/simulation-speed.md),
which a loop calling a compiled integrator thousands of times pays on every call.
``Function.buffer()`` binds numpy arrays to the inputs and outputs instead; a call then costs
about 1 us.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np

__all__ = ["BufferedFunction"]


class BufferedFunction:
    """``fn`` evaluated in place on preallocated arrays.

    Parameters
    ----------
    fn : casadi.Function
        Every input and output must be dense.

    Attributes
    ----------
    inputs, outputs : list of ndarray
        One flat array per input and output, of length ``nnz``, in CasADi's column-major order
        (an (n, m) input is ``M.ravel(order="F")``).  Calling writes the arguments into
        ``inputs`` and the results into ``outputs``, which are overwritten by the next call.

    Each thread gets its own arrays (a simulator shared by the threads of a Dask worker must not
    have one thread's call overwrite another's arguments or results), so ``inputs`` and
    ``outputs`` are those of the calling thread.
    """

    def __init__(self, fn: ca.Function):
        for kind, n, sparsity in (("input", fn.n_in(), fn.sparsity_in), ("output", fn.n_out(), fn.sparsity_out)):
            for i in range(n):
                if not sparsity(i).is_dense():
                    raise ValueError(f"{fn.name()}: {kind} {i} is sparse; BufferedFunction needs dense ones")
        self.fn = fn
        self._local = threading.local()
        self._bound()

    def _bound(self):
        """This thread's (buffer, evaluate, inputs, outputs), made on its first call."""
        bound = getattr(self._local, "bound", None)
        if bound is None:
            fn = self.fn
            buffer, evaluate = fn.buffer()
            # At least one element, so that every memoryview has a valid address.
            inputs = [np.zeros(max(fn.nnz_in(i), 1)) for i in range(fn.n_in())]
            outputs = [np.zeros(max(fn.nnz_out(i), 1)) for i in range(fn.n_out())]
            for i, array in enumerate(inputs):
                buffer.set_arg(i, memoryview(array))
            for i, array in enumerate(outputs):
                buffer.set_res(i, memoryview(array))
            # The full arrays stay referenced through the views, so the bound memory stays alive.
            bound = self._local.bound = (buffer, evaluate, [a[:fn.nnz_in(i)] for i, a in enumerate(inputs)],
                                         [a[:fn.nnz_out(i)] for i, a in enumerate(outputs)])
        return bound

    @property
    def inputs(self) -> list[np.ndarray]:
        return self._bound()[2]

    @property
    def outputs(self) -> list[np.ndarray]:
        return self._bound()[3]

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate with ``args`` (flat, column-major, or scalars); returns ``outputs`` (not copies)."""
        inputs = self._bound()[2]
        if len(args) != len(inputs):
            raise ValueError(f"{self.fn.name()} takes {len(inputs)} arguments, got {len(args)}")
        for target, value in zip(inputs, args):
            target[:] = value
        return self.evaluate()

    def evaluate(self) -> list[np.ndarray]:
        """Evaluate on what ``inputs`` hold now (a caller may update only some of them in place);
        returns ``outputs`` (not copies)."""
        buffer, evaluate, _, outputs = self._bound()
        evaluate()
        if buffer.ret() != 0:
            raise RuntimeError(f"evaluating {self.fn.name()} failed (status {buffer.ret()})")
        return outputs
