"""The thread budget: how many intra-op threads a process that runs torch or BLAS may use.

A process is given some cores — ``--jobs`` workers share this machine's, a Dask worker
thread is one core, ``OMP_NUM_THREADS`` says so outright — and its torch threads must not
exceed them (``thread_budget``: training, the features pass, the benches use it whole).

Closed-loop policy work (the backbones on each new image, then one decoder call per
token) runs on one thread (``policy_threads``), batched or not: decoding is a long chain
of small matrix products, and with two intra-op threads on a busy 2-core machine every
product waits for a descheduled thread that OpenMP keeps spinning for. Measured
(bench/results/evaluate.json): two threads cost several times the CPU-seconds of one, at
batch 1 and at batch 8 alike. The cores go to more ``--jobs`` processes and bigger
batches instead.

    from pipeline.threads import use_thread_budget
    use_thread_budget(jobs=2)          # at the start of a worker / a command

Layers: ``pipeline`` knows no torch at import; torch is set only where it is importable.
"""
from __future__ import annotations

import os
import sys

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
"""The variables BLAS and OpenMP libraries read at start-up (children inherit them)."""
GIVEN_OMP_NUM_THREADS = os.environ.get("OMP_NUM_THREADS")
"""``OMP_NUM_THREADS`` as this process was started with (``set_threads`` rewrites it for
a torch imported later and for child processes)."""


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, which a container or ``taskset`` narrows)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _dask_worker_threads() -> int | None:
    """Threads of the Dask worker this code runs in, or None outside one."""
    try:
        from distributed import get_worker
    except ImportError:
        return None
    try:
        return int(get_worker().state.nthreads)
    except (ValueError, AttributeError):  # not inside a worker
        return None


def thread_budget(jobs: int | None = None) -> int:
    """Intra-op threads for this process, in this order of precedence:

    1. ``OMP_NUM_THREADS`` when it is set to a positive integer: the user's (or joblib's,
       which sets it to cores // n_jobs in its workers unless the user did) explicit choice;
    2. inside a Dask worker: 1 (each of its threads is one core, and each runs a task);
    3. the available cores divided by ``jobs`` (the processes sharing them; default
       ``LOCAL_WORLD_SIZE`` under torchrun, else 1), at least 1."""
    value = (GIVEN_OMP_NUM_THREADS or "").strip()
    if value.isdigit() and int(value) >= 1:
        return int(value)
    if _dask_worker_threads() is not None:
        return 1
    if jobs is None:
        jobs = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return max(1, available_cores() // max(1, int(jobs)))


POLICY_THREADS = 1
"""Intra-op threads of closed-loop policy work at every batch size measured (1–32
episodes; bench/evaluate.py's ``batch8_2t`` row is the evidence to re-measure on other machines)."""


def policy_threads(budget: int) -> int:
    """Threads for a learned policy's backbones and decoder within ``budget``."""
    return max(1, min(POLICY_THREADS, int(budget)))


def set_threads(n: int) -> int:
    """torch's intra-op threads = ``n``: set now when torch is imported; otherwise through
    the variables, which torch reads when it is imported later (a heuristic-only worker
    never pays torch's import). Child processes inherit the variables. Returns ``n``."""
    n = max(1, int(n))
    torch = sys.modules.get("torch")
    if torch is None:
        for name in THREAD_VARIABLES:
            os.environ[name] = str(n)
    elif torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def use_thread_budget(jobs: int | None = None) -> int:
    """``set_threads(thread_budget(jobs))``: call once where a process starts its torch work."""
    return set_threads(thread_budget(jobs))
