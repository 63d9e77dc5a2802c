"""Radau IIA (3 stages, order 5) with step-size control, built from a symbolic model and JIT-compiled.

Why: in rolling contact the coupled plant has a radial mode at about 1049 rad/s with a damping
ratio of 2.6e-4 beside wall-friction rates of ~1e5 1/s.  BDF orders 3-5 (CVODES) are unstable that
close to the imaginary axis, so CVODES holds steps of ~1.5e-4 s whatever its tolerance.  Radau IIA
is L-stable at every step size, so its steps are limited by accuracy alone.

What is built, all from the model's CasADi expressions (no second copy of the dynamics):

* one step: the stage equations solved by simplified Newton with the Jacobian at the step's start,
  decoupled by the eigenvectors of A^-1 into one real and one complex n x n system (Hairer &
  Wanner, *Solving ODEs II*, IV.8), each factorised once per step by Gaussian elimination written
  out on the symbolic entries (structural zeros of the Jacobian are skipped).  No pivoting: the
  matrices are gamma/h I - J, diagonally dominant for small h; where a large step meets a bad pivot
  the step fails its error or Newton test (or gives NaN) and is retried smaller.
* the embedded error estimate of RADAU5 (filtered through (gamma/h I - J)^-1, and re-filtered once
  where the first estimate exceeds 1, as RADAU5 does after a rejection), scaled per state by
  ``atol + rtol max(|x0|, |x1|)``, RMS over states; a step is accepted when it is <= 1 and the
  last Newton increment is below ``min(0.03, sqrt(rtol))`` of the same scale.
* the step-size controller ``h <- h clip(0.9 err^(-1/4), 0.2, 5)`` (halving on a Newton failure),
  steps landing on the output grid, and the next step's stage values extrapolated from the last
  step's collocation polynomial.
* ``attempts_per_interval`` such attempts per output interval, each a CasADi ``conditional`` that
  does nothing once the interval is finished, accumulated with ``mapaccum`` and JIT-compiled into
  one C function per model.  An interval that needs more attempts is continued from Python.

The inputs are held over each output interval (as the CVODES path does); a one-step method needs no
restart where they jump.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["RadauIntegrator", "RadauFailure", "radau_step_function", "compiled", "compiler_available",
           "RADAU_TABLEAU"]

_S6 = math.sqrt(6.0)
RADAU_TABLEAU = {
    "A": np.array([[(88 - 7 * _S6) / 360, (296 - 169 * _S6) / 1800, (-2 + 3 * _S6) / 225],
                   [(296 + 169 * _S6) / 1800, (88 + 7 * _S6) / 360, (-2 - 3 * _S6) / 225],
                   [(16 - _S6) / 36, (16 + _S6) / 36, 1 / 9]]),
    "c": np.array([(4 - _S6) / 10, (4 + _S6) / 10, 1.0]),
}
# Error-estimate weights of RADAU5 (Hairer & Wanner IV.8, eq. 8.19 with gamma_0 folded in).
_DD = np.array([-(13 + 7 * _S6) / 3, (-13 + 7 * _S6) / 3, -1 / 3])


def _decoupling():
    """T with T^-1 A^-1 T = [[gamma, 0, 0], [0, alpha, beta], [0, -beta, alpha]]."""
    a_inv = np.linalg.inv(RADAU_TABLEAU["A"])
    lam, vec = np.linalg.eig(a_inv)
    real, cplx = int(np.argmin(abs(lam.imag))), int(np.argmax(lam.imag))
    T = np.column_stack([vec[:, real].real, vec[:, cplx].real, vec[:, cplx].imag])
    T_inv = np.linalg.inv(T)
    lam_block = T_inv @ a_inv @ T
    gamma, alpha, beta = lam_block[0, 0], lam_block[1, 1], lam_block[1, 2]
    assert np.allclose(lam_block, [[gamma, 0, 0], [0, alpha, beta], [0, -beta, alpha]], atol=1e-10)
    return T, T_inv, gamma, alpha, beta


_T, _T_INV, _GAMMA, _ALPHA, _BETA = _decoupling()


def _extrapolation(r):
    """P(r): stage guesses of the next step (length r h) from the last step's stages, Z_new = P Z_old.

    The collocation polynomial through (0, 0), (c_i, Z_i) is evaluated at 1 + r c_i, minus Z_3
    (the new step starts at x0 + Z_3).  ``r`` may be symbolic.
    """
    nodes = np.concatenate([[0.0], RADAU_TABLEAU["c"]])
    P = [[None] * 3 for _ in range(3)]
    for i in range(3):
        s = 1.0 + r * RADAU_TABLEAU["c"][i]
        for j in range(3):
            basis = 1.0
            for k in range(4):
                if k != j + 1:
                    basis = basis * (s - nodes[k]) / (nodes[j + 1] - nodes[k])
            P[i][j] = basis - (1.0 if j == 2 else 0.0)
    return P


class _Complex:
    """A complex number as a (real, imaginary) pair of SX scalars, for the complex elimination."""

    __slots__ = ("re", "im")

    def __init__(self, re, im):
        self.re, self.im = re, im

    def __sub__(self, other):
        return _Complex(self.re - other.re, self.im - other.im)

    def __mul__(self, other):
        return _Complex(self.re * other.re - self.im * other.im, self.re * other.im + self.im * other.re)

    def is_zero(self) -> bool:
        return self.re.is_zero() and self.im.is_zero()

    def inverse(self):
        d = 1.0 / (self.re * self.re + self.im * self.im)
        return _Complex(self.re * d, -self.im * d)


def _real_inverse(a):
    return 1.0 / a


def _eliminate(M, inverse):
    """Gaussian elimination without pivoting on a dense list of symbolic entries.

    Returns ``solve(b)``; entries that are structurally zero are skipped, so the Jacobian's
    sparsity carries through.  ``inverse`` inverts a pivot (real or complex).
    """
    n = len(M)
    U = [row[:] for row in M]
    L = [[None] * n for _ in range(n)]
    pivot_inv = [None] * n
    for k in range(n):
        pivot_inv[k] = inverse(U[k][k])
        for i in range(k + 1, n):
            if U[i][k].is_zero():
                continue
            L[i][k] = U[i][k] * pivot_inv[k]
            for j in range(k + 1, n):
                if not U[k][j].is_zero():
                    U[i][j] = U[i][j] - L[i][k] * U[k][j]

    def solve(b):
        y = list(b)
        for i in range(n):
            for k in range(i):
                if L[i][k] is not None:
                    y[i] = y[i] - L[i][k] * y[k]
        x = [None] * n
        for i in reversed(range(n)):
            s = y[i]
            for j in range(i + 1, n):
                if not U[i][j].is_zero():
                    s = s - U[i][j] * x[j]
            x[i] = s * pivot_inv[i]
        return x

    return solve


def radau_step_function(model, rtol: float, atol: float, newton_iterations: int = 5) -> ca.Function:
    """One Radau IIA step of ``model``: ``(x, Z_guess, u, p, h) -> (x1, Z, err, newton)``.

    ``Z`` (3 nx) are the stage increments X_i - x; ``err`` the scaled error estimate (accept if
    <= 1); ``newton`` the scaled Newton error left, estimated from the last increment and the
    observed contraction (1e300 or more if the iteration does not contract).  Shapes: x (nx,), Z (3 nx,).
    """
    x, u, p = model.x, model.u, model.p
    n = x.shape[0]
    h = ca.SX.sym("h")
    z_guess = ca.SX.sym("z_guess", 3 * n)
    f = ca.Function("f", [x, u, p], [model.rhs])
    J = ca.jacobian(model.rhs, x)
    J = [[J[i, j] for j in range(n)] for i in range(n)]
    zero = ca.SX(0)
    E1 = [[(_GAMMA / h if i == j else zero) - J[i][j] for j in range(n)] for i in range(n)]
    E2 = [[_Complex((_ALPHA / h if i == j else zero) - J[i][j], -_BETA / h if i == j else zero)
           for j in range(n)] for i in range(n)]
    solve_real = _eliminate(E1, _real_inverse)
    solve_complex = _eliminate(E2, _Complex.inverse)

    def transform(M, V):
        return [sum(M[i, k] * V[k] for k in range(3)) for i in range(3)]

    W = transform(_T_INV, [z_guess[i * n:(i + 1) * n] for i in range(3)])
    dW = dW_previous = None
    for _ in range(newton_iterations):
        dW_previous = dW
        Z = transform(_T, W)
        TF = transform(_T_INV, [f(x + Z[i], u, p) for i in range(3)])
        r1 = TF[0] - _GAMMA / h * W[0]
        r2 = TF[1] - (_ALPHA * W[1] + _BETA * W[2]) / h
        r3 = TF[2] - (-_BETA * W[1] + _ALPHA * W[2]) / h
        d1 = ca.vertcat(*solve_real([r1[i] for i in range(n)]))
        d23 = solve_complex([_Complex(r2[i], r3[i]) for i in range(n)])
        dW = (d1, ca.vertcat(*[c.re for c in d23]), ca.vertcat(*[c.im for c in d23]))
        W = [W[k] + dW[k] for k in range(3)]
    Z = transform(_T, W)
    x1 = x + Z[2]
    scale = atol + rtol * ca.fmax(ca.fabs(x), ca.fabs(x1))
    weighted = (_DD[0] * Z[0] + _DD[1] * Z[1] + _DD[2] * Z[2]) / h
    g1 = model.rhs + weighted
    e1 = ca.vertcat(*solve_real([g1[i] for i in range(n)]))
    err1 = ca.sqrt(ca.sumsqr(e1 / scale) / n)
    g2 = f(x + e1, u, p) + weighted
    e2 = ca.vertcat(*solve_real([g2[i] for i in range(n)]))
    err2 = ca.sqrt(ca.sumsqr(e2 / scale) / n)
    err = ca.if_else(err1 <= 1, err1, err2)
    def scaled(d):
        return ca.sqrt(ca.sumsqr(ca.vertcat(*transform(_T, list(d))) / ca.repmat(scale, 3, 1)) / (3 * n))

    # Newton error left after the last iteration: theta / (1 - theta) |last increment|, with
    # theta the observed contraction (RADAU5's test); a non-contracting iteration is a failure.
    last = scaled(dW)
    if dW_previous is None:
        newton = last
    else:
        theta = last / ca.fmax(scaled(dW_previous), 1e-300)
        # An increment already at round-off level (scaled < 1e-8) has converged whatever theta says.
        newton = ca.if_else(theta < 0.99, theta / (1 - theta) * last, ca.if_else(last < 1e-8, last, 1e300 + last))
    outputs = [x1, ca.vertcat(*Z), err, newton]
    if hasattr(ca, "cse"):
        outputs = ca.cse(outputs)
    return ca.Function("radau_step", [x, z_guess, u, p, h], outputs,
                       ["x", "z_guess", "u", "p", "h"], ["x1", "z", "err", "newton"])


#: Compiled functions live here, one shared library per generated C source (and machine).
CACHE_DIR = Path(os.environ.get("STICKSLIP_CACHE", Path.home() / ".cache" / "stickslip")) / "compiled"
_COMPILER_FLAGS = ["-O3", "-march=native", "-shared", "-fPIC"]
_LOADED: dict[str, ca.Function] = {}


def compiler_available() -> bool:
    """True when a C compiler (``$CC``, else ``gcc`` or ``cc``) is on the PATH."""
    return _compiler() is not None


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return name
    return None


def _machine_tag() -> str:
    """-march=native code runs only on this kind of CPU: it is part of the cache key."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as info:
            cpu += next((line for line in info if line.startswith(("model name", "flags"))), "")
    except OSError:
        pass
    return f"{platform.machine()}|{cpu}|{ca.__version__}"


def _writable_cache() -> Path:
    """CACHE_DIR, or a per-user directory under the system temporary directory when CACHE_DIR cannot
    be written (a read-only home): the compiled code is then rebuilt once per boot, not lost."""
    for candidate in (CACHE_DIR, Path(tempfile.gettempdir()) / f"stickslip-compiled-{os.getuid()}"):
        try:
            candidate.mkdir(parents=True, exist_ok=True)
            probe = candidate / f".probe.{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
            return candidate
        except OSError:
            continue
    raise RuntimeError(f"cannot write compiled code to {CACHE_DIR} nor to the temporary directory "
                       "(set STICKSLIP_CACHE to a writable directory)")


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to a shared library with the system C compiler, cached on disk.

    The key is a hash of the generated C source, the flags and the machine, so a model, tolerance
    or CasADi version that changes the code compiles anew, and an unchanged one is loaded in
    milliseconds (the first compile takes 1-3 s).  Concurrent processes may race to compile: each
    writes its own temporary file and renames it into place.  Raises RuntimeError without a
    compiler.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc)")
    generator = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    generator.add(fn)
    source = generator.dump()
    with tempfile.TemporaryDirectory() as scratch:
        key = hashlib.sha256("\n".join([source, " ".join(_COMPILER_FLAGS), cc, _machine_tag()]).encode()).hexdigest()[:24]
        if key in _LOADED:
            return _LOADED[key]
        cache = _writable_cache()
        library = cache / f"{fn.name()}_{key}.so"
        if not library.exists():
            c_file = Path(scratch) / f"{fn.name()}.c"
            c_file.write_text(source)
            partial = cache / f".{library.name}.{os.getpid()}.tmp"
            result = subprocess.run([cc, *_COMPILER_FLAGS, str(c_file), "-o", str(partial), "-lm"],
                                    capture_output=True, text=True)
            if result.returncode != 0:
                partial.unlink(missing_ok=True)
                raise RuntimeError(f"{cc} failed on {fn.name()}: {result.stderr.strip()[-500:]}")
            os.replace(partial, library)
    loaded = _LOADED[key] = ca.external(fn.name(), str(library))
    return loaded


class RadauFailure(RuntimeError):
    """The step size fell below ``min_step`` (or the state went non-finite); ``time`` says where."""

    def __init__(self, message: str, time: float, state: np.ndarray):
        super().__init__(message)
        self.time, self.state = time, state


class RadauIntegrator:
    """Adaptive Radau IIA on a uniform output grid of step ``dt`` [s] (inputs held over each step).

    Parameters
    ----------
    model : SymbolicModel
    dt : float
        Output step [s]; every step lands on it.
    rtol, atol : float
        Per-step error tolerances (see the module docstring for the norm).
    newton_iterations : int
        Simplified-Newton iterations per step (fixed: the step is one straight-line C function).
    attempts_per_interval : int
        Step attempts compiled into one output interval; an interval needing more is continued.
    max_step : float
        Largest step [s]; capped at ``dt`` by the grid anyway.
    min_step : float
        A step below this [s] is a failure (:class:`RadauFailure`).
    jit : bool
        Compile with the system C compiler (needs gcc, ~1-2 s once per model).  Without it the
        CasADi virtual machine runs the same function ~10x slower.

    The integrator keeps one piece of memory between calls, the last accepted step size, as a
    hint for the next call (it changes speed, not results beyond the tolerance).
    """

    STATE_EXTRA = 5  # h of the last accepted step, proposed h, accepted, rejected, last rejected

    def __init__(self, model, dt: float, rtol: float = 1e-7, atol: float = 1e-10, newton_iterations: int = 5,
                 attempts_per_interval: int = 24, max_step: float | None = None, min_step: float = 1e-10,
                 jit: bool = True):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt = {dt!r} s: must be finite and > 0")
        if not (rtol > 0 and atol > 0):
            raise ValueError(f"rtol = {rtol}, atol = {atol}: must be > 0")
        if not (isinstance(newton_iterations, int) and newton_iterations >= 1):
            raise ValueError(f"newton_iterations = {newton_iterations!r}: must be an integer >= 1")
        if not (isinstance(attempts_per_interval, int) and attempts_per_interval >= 1):
            raise ValueError(f"attempts_per_interval = {attempts_per_interval!r}: must be an integer >= 1")
        self.model, self.dt, self.rtol, self.atol = model, float(dt), float(rtol), float(atol)
        self.max_step = float(dt if max_step is None else min(max_step, dt))
        self.min_step = float(min_step)
        self.newton_tolerance = max(10 * np.finfo(float).eps / rtol, min(0.03, math.sqrt(rtol)))
        self.jit = jit
        nx = model.nx
        self.nx = nx
        self._h_hint = None
        step = radau_step_function(model, rtol, atol, newton_iterations)

        # One attempt.  State s = [x, Z of the last accepted step, its h, the proposed h,
        # accepted count, rejected count, last attempt rejected (0/1), time left in the interval].
        ns = 4 * nx + self.STATE_EXTRA + 1
        s = ca.SX.sym("s", ns)
        u, p = ca.SX.sym("u", model.nu), ca.SX.sym("p", model.p.shape[0])
        xk, z_acc = s[:nx], s[nx:4 * nx]
        h_acc, h, n_acc, n_rej, rejected, t_rem = (s[4 * nx + i] for i in range(6))
        # Land on the grid: take the rest if it is within 1 % of a step, split it in two if it is
        # within two steps (no sliver steps).
        h_try = ca.if_else(t_rem <= 1.01 * h, t_rem, ca.if_else(t_rem < 2 * h, 0.5 * t_rem, h))
        P = _extrapolation(h_try / h_acc)
        Za = [z_acc[i * nx:(i + 1) * nx] for i in range(3)]
        z_guess = ca.vertcat(*[sum(P[i][j] * Za[j] for j in range(3)) for i in range(3)])
        x1, z1, err, newton = step(xk, z_guess, u, p, h_try)
        newton_ok = newton <= self.newton_tolerance
        accept = ca.logic_and(err <= 1, newton_ok)        # False for NaN
        finite_err = err <= 1e300                         # False for NaN and inf
        grow = ca.fmin(4.0, ca.fmax(0.2, 0.9 * ca.fmax(err, 1e-12) ** -0.25))
        grow = ca.if_else(rejected, ca.fmin(grow, 1.0), grow)   # no growth right after a rejection
        factor = ca.if_else(ca.logic_and(finite_err, newton_ok), grow, ca.if_else(finite_err, 0.5, 0.25))
        h_next = ca.fmin(self.max_step, h_try * factor)
        s_next = ca.vertcat(
            ca.if_else(accept, x1, xk),
            ca.if_else(accept, z1, z_acc),
            ca.if_else(accept, h_try, h_acc),
            # After a shortened landing step keep the controller's own proposal.
            ca.if_else(ca.logic_and(accept, h_try < h), ca.fmax(h, h_next), h_next),
            n_acc + accept, n_rej + (1 - accept), 1 - accept,
            ca.if_else(accept, t_rem - h_try, t_rem))
        attempt = ca.Function("radau_attempt", [s, u, p], [s_next])
        idle = ca.Function("radau_idle", [s, u, p], [s])
        switch = ca.Function.conditional("radau_switch", [idle], attempt)
        sm = ca.MX.sym("s", s.shape[0])
        um, pm = ca.MX.sym("u", model.nu), ca.MX.sym("p", model.p.shape[0])
        # Stop attempting once the interval is done or the step has collapsed below min_step.
        active = ca.logic_and(sm[-1] > 0, sm[4 * nx + 1] >= self.min_step)
        guarded = ca.Function("radau_guarded", [sm, um, pm], [switch(active, sm, um, pm)])
        attempts = guarded.fold(attempts_per_interval)
        # One output interval: start with t_rem = dt; returns the state (t_rem > 0: unfinished).
        interval = ca.Function("radau_interval", [sm, um, pm], [attempts(sm, um, pm)])
        self._interval = compiled(interval) if jit else interval
        self._chunks = {}
        self.max_call = 256

    def _chunk(self, m: int) -> ca.Function:
        fn = self._chunks.get(m)
        if fn is None:
            body = self._chunks.get("body")
            if body is None:
                sm = ca.MX.sym("s", 4 * self.nx + self.STATE_EXTRA + 1)
                um, pm = ca.MX.sym("u", self.model.nu), ca.MX.sym("p", self.model.p.shape[0])
                # Each interval restarts its clock: t_rem = dt at its start.
                body = self._chunks["body"] = ca.Function(
                    "radau_reset", [sm, um, pm], [self._interval(ca.vertcat(sm[:-1], self.dt), um, pm)])
            fn = self._chunks[m] = body.mapaccum("radau_chunk", m)
        return fn

    def integrate(self, x0, U, p, t0: float = 0.0):
        """States at ``t0 + dt, ..., t0 + m dt`` from ``x0``, input ``U[k]`` held over interval k.

        ``U``: (m, nu).  Returns ``(X, stats)``, X of shape (m, nx); stats counts accepted and
        rejected steps.  Raises :class:`RadauFailure` with the time and state where the step size
        collapsed or the state went non-finite.
        """
        nx = self.nx
        U = np.atleast_2d(np.asarray(U, float))
        m = U.shape[0]
        p = np.asarray(p, float).ravel()
        X = np.empty((m, nx))
        h0 = self._h_hint or min(self.max_step, 0.1 * self.dt)
        s = np.concatenate([np.asarray(x0, float).ravel(), np.zeros(3 * nx), [h0, h0, 0.0, 0.0, 0.0, self.dt]])
        k = 0
        # Intervals per call: an unfinished interval discards the rest of its call, so calls are
        # short after one and grow again (x2) while every interval finishes.
        span = self.max_call
        while k < m:
            n_call = min(span, m - k)
            S = np.asarray(self._chunk(n_call)(s, U[k:k + n_call].T, p))
            unfinished = S[-1] > 0
            done = int(np.argmax(unfinished)) if unfinished.any() else n_call
            finite = np.all(np.isfinite(S[:nx, :done + 1]), axis=0)
            if not finite.all():     # a rejected step never enters the state: this is a defect
                bad = int(np.argmin(finite))
                raise RadauFailure("non-finite state", t0 + (k + bad) * self.dt,
                                   S[:nx, bad - 1].copy() if bad else np.asarray(s[:nx]).copy())
            X[k:k + done] = S[:nx, :done].T
            k += done
            if done == n_call:
                s = S[:, -1]
                span = min(2 * span, self.max_call)
                continue
            span = 8
            # Interval k needs more attempts than one call holds: continue it until it is done.
            s = S[:, done]
            while s[-1] > 0:
                if s[4 * nx + 1] < self.min_step:
                    raise RadauFailure(f"step size {s[4 * nx + 1]:.3g} s below min_step = {self.min_step:g} s",
                                       t0 + (k + 1) * self.dt - s[-1], s[:nx].copy())
                s = np.asarray(self._interval(s, U[k], p)).ravel()
                if not np.all(np.isfinite(s[:nx])):
                    raise RadauFailure("non-finite state", t0 + (k + 1) * self.dt - s[-1], s[:nx].copy())
            X[k] = s[:nx]     # the next call resets the interval clock
            k += 1
        self._h_hint = float(s[4 * nx + 1])
        return X, {"nsteps": int(s[4 * nx + 2]), "netfails": int(s[4 * nx + 3])}
