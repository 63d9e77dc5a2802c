"""The sweep engine: a list of cases and one function of a case, run in parallel, resumable.

Every sweep of the toolbox (the benchmark matrix, the envelope maps, tool sizing) is a list of
:class:`SweepCase` and a *case function* ``fn(case.payload) -> dict`` (a module-level function, so
that it pickles to worker processes or Dask workers).  :func:`run_sweep`

* runs the cases in parallel processes on this machine by default (``workers``, default the number
  of cores), or on a Dask distributed cluster with ``scheduler="tcp://host:port"``;
* shows a progress bar (tqdm) on standard error;
* writes each case's result as its own JSON file, atomically (a temporary file renamed into place),
  so that a sweep interrupted by Ctrl-C or ``kill -9`` and run again skips the cases that are done
  and loses at most those in flight;
* records a case that raises as ``{"status": "failed", "error": ...}`` and goes on.

Results are plain JSON-able dicts; :func:`load_results` reads them back.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from toolbox.serialization import jsonable

__all__ = ["SweepCase", "SweepReport", "run_sweep", "load_results", "case_key", "add_sweep_options",
           "check_sweep_options"]


#: Hashed into every case key: raised whenever a built-in strategy's behaviour changes, so that a cached outcome of
#: the old code (a window, a benchmark or envelope case) is never read back as the new code's.
#: 2: the NMPC's Z-Torque start (controllers.mpc.NMPCSettings.startup); 3: the start abandoned on a string that holds
#: more than the design's break-out torque (NMPCSettings.startup_abort_margin).
STRATEGY_REVISION = 3


def case_key(*parts: Any) -> str:
    """A file-safe key for a case from its labels (readable prefix + short hash of everything and
    :data:`STRATEGY_REVISION`)."""
    text = json.dumps(jsonable([*parts, f"revision {STRATEGY_REVISION}"], fallback=repr), sort_keys=True)
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    readable = "_".join(str(p) for p in parts if isinstance(p, (str, int, float)))
    readable = "".join(c if c.isalnum() or c in "-_." else "-" for c in readable)[:80]
    return f"{readable}_{digest}" if readable else digest


@dataclass(frozen=True)
class SweepCase:
    """One case: a unique ``key`` (its file name), labels for the dataset, and the payload for the function."""

    key: str
    labels: dict
    payload: Any


@dataclass
class SweepReport:
    """What a sweep did: results by key, and counts."""

    results: dict[str, dict]
    ran: int = 0
    skipped: int = 0
    failed: int = 0
    wall_time_s: float = 0.0
    failures: list = field(default_factory=list)


def _atomic_write(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(jsonable(data, fallback=str), f, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _read(path: Path) -> dict | None:
    """A finished case's result, or None if the file is missing or damaged (it is then run again)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and "status" in data else None


def _guarded(fn: Callable[[Any], dict], payload: Any) -> dict:
    """Run one case; an exception becomes a failed record (the sweep goes on)."""
    start, cpu = time.perf_counter(), time.process_time()
    try:
        out = dict(fn(payload))
        out.setdefault("status", "completed")
    except Exception as err:  # noqa: BLE001 - a sweep records any case failure and goes on
        out = {"status": "failed", "error": f"{type(err).__name__}: {err}",
               "traceback": traceback.format_exc(limit=8)}
    out["case_wall_time_s"] = time.perf_counter() - start
    # this process's CPU time: what the case costs on a machine not shared (the wall time counts the load too)
    out["case_cpu_time_s"] = time.process_time() - cpu
    return out


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit="case", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True)


def run_sweep(cases: Sequence[SweepCase], fn: Callable[[Any], dict], out_dir: str | Path, *,
              workers: int | None = None, scheduler: str | None = None, progress: bool = True,
              desc: str = "cases", resume: bool = True) -> SweepReport:
    """Run ``fn`` on every case not already done in ``out_dir``; returns every result (old and new).

    Parameters
    ----------
    cases : sequence of SweepCase
        Keys must be unique.
    fn : callable
        ``fn(payload) -> dict`` of JSON-able values; module-level (it is pickled to the workers).
    out_dir : path
        Each case's result goes to ``out_dir/cases/<key>.json``, with its labels.
    workers : int, optional
        Local processes (default ``os.cpu_count()``); 1 runs in this process (no pool).
    scheduler : str, optional
        Address of a Dask distributed scheduler: the cases run on that cluster instead.
    resume : bool
        Skip cases whose result file exists, reads back and did not fail (default: a case that raised runs
        again); ``False`` runs them all again.
    """
    keys = [c.key for c in cases]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"sweep case keys must be unique; repeated: {', '.join(dup[:5])}")
    case_dir = Path(out_dir) / "cases"
    case_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results: dict[str, dict] = {}
    todo: list[SweepCase] = []
    for c in cases:
        done = _read(case_dir / f"{c.key}.json") if resume else None
        # A case that raised is run again: a crash (a worker killed, code changed underneath) is not a result,
        # and a report built on the cached failure would silently count it as an outcome.
        if done is not None and done.get("status") != "failed":
            results[c.key] = done
        else:
            todo.append(c)
    report = SweepReport(results, skipped=len(results))
    bar = _progress(len(cases), len(results), desc, progress)

    def finish(case: SweepCase, out: dict) -> None:
        # In memory exactly what a re-run reads from disk: plain JSON values.
        out = jsonable({**out, "key": case.key, "labels": case.labels}, fallback=str)
        _atomic_write(case_dir / f"{case.key}.json", out)
        results[case.key] = out
        report.ran += 1
        if out.get("status") == "failed":
            report.failed += 1
            report.failures.append((case.key, out.get("error", "")))
        bar.update(1)

    try:
        if not todo:
            pass
        elif scheduler is not None:
            _run_dask(todo, fn, scheduler, finish)
        elif (workers or os.cpu_count() or 1) <= 1 or len(todo) == 1:
            for c in todo:
                finish(c, _guarded(fn, c.payload))
        else:
            _run_pool(todo, fn, workers or os.cpu_count() or 1, finish)
    finally:
        bar.close()
    report.wall_time_s = time.perf_counter() - start
    return report


def _exit_with_parent(parent: int) -> None:
    """Pool-worker initializer: the worker dies with the sweep's process, even if that is killed with -9.

    On Linux the kernel sends SIGKILL when the parent dies (``prctl(PR_SET_PDEATHSIG)``); everywhere a
    daemon thread also checks once a second that the parent is still the one that started the worker
    (an orphan is re-parented) and exits.  Without them a worker in a case, or blocked on the pool's
    queue lock, outlived a killed sweep, asleep.
    """
    import signal
    import threading
    if sys.platform.startswith("linux"):
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):   # pragma: no cover - no libc prctl: the thread below still acts
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    if os.getppid() != parent:   # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=watch, name="stickslip-parent-watch", daemon=True).start()


def _run_pool(todo: Sequence[SweepCase], fn, workers: int, finish) -> None:
    import multiprocessing
    # fork is fastest on Linux (the workers inherit the imported CasADi); spawn elsewhere.
    method = "fork" if sys.platform.startswith("linux") else "spawn"
    with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context(method),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(_guarded, fn, c.payload): c for c in todo}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                case = pending.pop(fut)
                try:
                    out = fut.result()
                except Exception as err:  # noqa: BLE001 - a worker that died (e.g. killed) fails its case only
                    out = {"status": "failed", "error": f"worker failed: {type(err).__name__}: {err}"}
                finish(case, out)


def _run_dask(todo: Sequence[SweepCase], fn, scheduler: str, finish) -> None:
    try:
        from distributed import Client, as_completed
    except ModuleNotFoundError:  # pragma: no cover - depends on the installation
        raise ValueError("--scheduler needs dask.distributed: pip install -e \".[cluster]\"") from None
    with Client(scheduler, timeout="20s") as client:
        futures = {client.submit(_guarded, fn, c.payload, key=f"stickslip-{c.key}", pure=False): c for c in todo}
        for fut in as_completed(futures):
            case = futures[fut]
            try:
                out = fut.result()
            except Exception as err:  # noqa: BLE001
                out = {"status": "failed", "error": f"dask task failed: {type(err).__name__}: {err}"}
            finish(case, out)


def load_results(out_dir: str | Path, keys: Iterable[str] | None = None) -> dict[str, dict]:
    """The results in ``out_dir/cases`` (all, or those of ``keys``); damaged files are left out."""
    case_dir = Path(out_dir) / "cases"
    paths = sorted(case_dir.glob("*.json")) if keys is None else [case_dir / f"{k}.json" for k in keys]
    out = {}
    for p in paths:
        data = _read(p)
        if data is not None:
            out[p.stem] = data
    return out


def add_sweep_options(p) -> None:
    """--workers, --scheduler, --no-progress, --fresh: how a sweep runs (studies/sweep.py)."""
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the cases on a Dask distributed cluster at ADDRESS (e.g. tcp://127.0.0.1:8786)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--fresh", action="store_true",
                   help="run every case again (default: skip the cases already done in --out)")


def check_sweep_options(args) -> None:
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: must be >= 1")
