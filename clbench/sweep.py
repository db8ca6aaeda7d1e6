"""Sweeps: the cross product methods x sequences x seeds x variations, on a process pool or Ray.

Each job is an ordinary run (``protocol.resolve`` + ``execute``) with ``resume`` on, so a
finished run is skipped and a broken one continues from its last checkpoint; re-running a
sweep command after a crash does only the missing work.  Every job is resolved before any
starts, so one bad value fails the whole sweep with nothing written.  Workers pin torch to one
thread (the protocol does it), which is also what makes the numbers the same under every
executor.  Finished runs are published to ``<out>/leaderboards/<sequence>.csv``.
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from clbench.errors import ClbenchError, MissingExtraError
from clbench.protocol import RunRequest, execute, resolve


@dataclass(frozen=True)
class SweepSpec:
    methods: tuple[str, ...]
    sequences: tuple[str, ...]
    seeds: tuple[int, ...]
    out: Path
    overrides: tuple[str, ...] = ()
    vary: tuple[str, ...] = ()  # "key=v1,v2"
    task_aware: bool = False


def parse_seeds(text: str) -> tuple[int, ...]:
    """'0:5' -> 0..4, '3' -> (3,), '0,2,7' -> those."""
    try:
        if ":" in text:
            lo, hi = (int(p, 10) for p in text.split(":", 1))
            seeds = tuple(range(lo, hi))
        else:
            seeds = tuple(int(p, 10) for p in text.split(",") if p.strip())
    except ValueError:
        raise ClbenchError(f"--seeds {text!r} is not START:STOP or a comma list of integers") from None
    if not seeds or any(s < 0 for s in seeds):
        raise ClbenchError(f"--seeds {text!r} gives no non-negative seeds")
    return seeds


def variations(vary: Iterable[str]) -> list[list[str]]:
    """['lr=1e-3,1e-4', 'epochs=5,10'] -> the cross product as lists of --set items."""
    axes = []
    for item in vary:
        if "=" not in item:
            raise ClbenchError(f"--vary {item!r} is not KEY=V1,V2,...")
        key, values = item.split("=", 1)
        options = [v.strip() for v in values.split(",") if v.strip()]
        if not key.strip() or not options:
            raise ClbenchError(f"--vary {item!r} is not KEY=V1,V2,...")
        axes.append([f"{key.strip()}={v}" for v in options])
    return [list(combo) for combo in itertools.product(*axes)] if axes else [[]]


def jobs(spec: SweepSpec) -> list[RunRequest]:
    """Every run of the sweep, validated (raises ClbenchError before anything is written)."""
    out = []
    for method, seq, variant, seed in itertools.product(spec.methods, spec.sequences, variations(spec.vary), spec.seeds):
        req = RunRequest(method=method, seq=seq, seed=seed, out=spec.out, overrides=[*spec.overrides, *variant],
                         task_aware=spec.task_aware, resume=True)
        resolve(req)
        out.append(req)
    return out


@dataclass
class JobResult:
    request: RunRequest
    path: str
    average_success: float
    seconds: float
    skipped: bool


def run_job(req: RunRequest) -> JobResult:
    """One sweep job (a top-level function, so process pools and Ray can ship it)."""
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    resolved = resolve(req)
    from clbench import runs

    skipped = runs.is_finished(resolved.path)
    result = execute(resolved)
    return JobResult(req, str(result.path), float(result.metrics["average_success"]), time.perf_counter() - t0, skipped)


def run_local(requests: list[RunRequest], workers: int, on_done: Callable[[JobResult], None]) -> list[JobResult]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if workers <= 1:
        results = []
        for req in requests:
            results.append(run_job(req))
            on_done(results[-1])
        return results
    results = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(run_job, req) for req in requests]
        for fut in as_completed(futures):
            results.append(fut.result())
            on_done(results[-1])
    return results


def run_ray(requests: list[RunRequest], workers: int, address: str | None, on_done: Callable[[JobResult], None]) -> list[JobResult]:
    try:
        import ray
    except ImportError:
        raise MissingExtraError("ray", "--executor ray") from None
    own_temp = not os.environ.get("CLBENCH_RAY_TMP")
    temp = Path(os.environ.get("CLBENCH_RAY_TMP") or tempfile.mkdtemp(prefix="clbench-ray-"))
    token = temp / "auth-token"
    if not token.exists():
        token.parent.mkdir(parents=True, exist_ok=True)
        token.write_text(os.urandom(16).hex())
    # keeps ~/.ray untouched; a user's own setting wins, ours is undone with the temp dir below
    ours = "RAY_AUTH_TOKEN_PATH" not in os.environ
    if ours:
        os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:  # a private local cluster, bound to loopback, no dashboard
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, _temp_dir=str(temp),
                     _node_ip_address="127.0.0.1")
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        pending = {remote.remote(req): req for req in requests}
        results = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                results.append(ray.get(ref))
                on_done(results[-1])
        return results
    finally:
        if started:
            ray.shutdown()
        if ours:
            del os.environ["RAY_AUTH_TOKEN_PATH"]
        if own_temp:  # a private cluster's session files are of no use once it is down
            shutil.rmtree(temp, ignore_errors=True)


def sweep(spec: SweepSpec, executor: str = "local", workers: int = 1, ray_address: str | None = None,
          on_done: Callable[[JobResult], None] = lambda r: None, requests: list[RunRequest] | None = None) -> list[JobResult]:
    requests = requests if requests is not None else jobs(spec)
    if executor == "local":
        results = run_local(requests, workers, on_done)
    elif executor == "ray":
        results = run_ray(requests, workers, ray_address, on_done)
    else:
        raise ClbenchError(f"unknown executor {executor!r} (use local or ray)")
    _publish(spec.out, results)
    return sorted(results, key=lambda r: r.path)


def _publish(out: Path, results: list[JobResult]) -> None:
    from clbench import leaderboard as lb

    lb.publish_by_sequence([Path(r.path) for r in results], out / "leaderboards")
