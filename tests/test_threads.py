"""The thread budget (pipeline/threads.py): intra-op threads from the cores a process was given."""
from __future__ import annotations

import subprocess
import sys

import pipeline.threads as threads


def test_budget_is_omp_num_threads_else_dask_else_cores_per_job(monkeypatch):
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    monkeypatch.setattr(threads, "GIVEN_OMP_NUM_THREADS", None)
    monkeypatch.delenv("LOCAL_WORLD_SIZE", raising=False)
    assert threads.thread_budget() == 8
    assert threads.thread_budget(jobs=2) == 4
    assert threads.thread_budget(jobs=16) == 1  # never 0
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # torchrun --nproc_per_node 4
    assert threads.thread_budget() == 2
    monkeypatch.setattr(threads, "_dask_worker_threads", lambda: 2)
    assert threads.thread_budget(jobs=1) == 1  # a Dask worker thread is one core
    monkeypatch.setattr(threads, "GIVEN_OMP_NUM_THREADS", "3")
    assert threads.thread_budget(jobs=2) == 3  # an explicit OMP_NUM_THREADS wins
    monkeypatch.setattr(threads, "GIVEN_OMP_NUM_THREADS", "junk")
    assert threads.thread_budget(jobs=1) == 1
    assert threads.policy_threads(4) == 1


def test_set_threads_before_torch_is_imported_reaches_torch_and_children():
    code = ("import os; os.environ.pop('OMP_NUM_THREADS', None); import pipeline.threads as t; "
            "t.set_threads(1); import torch, subprocess, sys; "
            "child = subprocess.run([sys.executable, '-c', 'import os; print(os.environ[\"OMP_NUM_THREADS\"])'], "
            "capture_output=True, text=True).stdout.strip(); print(torch.get_num_threads(), child)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "1"]
