"""What orchestration costs beside the work, same run: Prefect per task run, and an idle Dask cluster per second.

    python bench/orchestration_overhead.py [--tasks 60] [--repeats 3] [--idle-seconds 20] [--small]

**Per task run.** Every unit of a job is one Prefect task run on a Dask worker (``flows.executor``); for photos a
unit is one scene×camera group, which in the PIV3CAMS layout holds one file. So what Prefect spends on a task run
is spent per file. Three ways, alternating, against one temporary Prefect server and a fresh 1-worker cluster each
time, each submitting our unit task (``flows.executor.unit_task``) for a job whose units do nothing:

- Prefect's default: every API client's SSL context is built from the CA bundle (``SSL_CERT_FILE`` or certifi's),
  and every task run's settings are dumped in the flow's process and rebuilt in the worker;
- one certificate (``flows._server.prefect_api``): for a plain-http API, the SSL contexts come from
  ``flows/plain-http-ca.pem``;
- ours: that, and the settings dumped and rebuilt once per run's settings (``flows._prefect_context``).

Each way runs a 2-task flow first (the cluster's first calls), then the measured flow of ``--tasks`` no-op tasks.
CPU is user + system of the flow's process (flow runner, Dask scheduler, nanny), of the Prefect server and of the
worker, divided by the number of tasks; it includes the flow run's own fixed cost, spread over the tasks.

**Per second, idle.** A local cluster of 1 and of 2 workers, with the ``LocalCluster`` arguments of
``flows.executor.local_cluster`` (which would impose our settings on both ways), left idle for
``--idle-seconds``: with Dask's defaults, and with ``flows._env.DASK_SETTINGS`` (no profiler, event-loop health
and memory checks every 500 ms), alternating. CPU of this process (scheduler and nannies) and of
each worker, as a share of one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")

from flows._env import configure_prefect_env  # noqa: E402

configure_prefect_env()

from prefect import flow  # noqa: E402


class NoopJob:
    """A job whose units do nothing: what is left of a unit's task run is Prefect's and Dask's."""

    kind = "bench"

    def run_unit(self, phase: str, unit) -> int:
        return unit.payload


@flow(name="bench-noop")
def noop_flow(n: int) -> int:
    from flows.executor import PrefectDaskExecutor
    from piv3etl.lifecycle import WorkUnit

    units = [WorkUnit(f"t{i}", i) for i in range(n)]
    return sum(result for _, result in PrefectDaskExecutor().map(NoopJob(), "noop", units))


def cpu_by_process(server_pid: int) -> dict[str, float]:
    me = psutil.Process()
    out = {"flow process": sum(me.cpu_times()[:2]), "server": 0.0, "worker": 0.0}
    for child in me.children(recursive=True):
        try:
            times = child.cpu_times()
            role = "server" if child.pid == server_pid or server_pid in [p.pid for p in child.parents()] else "worker"
            if "resource_tracker" in " ".join(child.cmdline()):
                continue
            out[role] += times.user + times.system
        except psutil.Error:
            continue
    return out


def ssl_context_ms(cert_file: str, n: int = 30) -> float:
    """CPU ms of what Prefect does for every API client: an SSL context from ``cert_file``."""
    import ssl

    start = time.process_time()
    for _ in range(n):
        ssl.create_default_context(cafile=cert_file)
    return (time.process_time() - start) / n * 1000


def one_way(server, server_pid: int, cert_file: str, reuse: bool, n: int) -> tuple[dict[str, float], float]:
    """CPU ms per task by process, and wall seconds, for ``n`` no-op tasks with API clients built from
    ``cert_file``, and the settings reused (``reuse``) or rebuilt for every task run as Prefect does."""
    from prefect.settings import PREFECT_API_SSL_CERT_FILE, PREFECT_API_URL, temporary_settings

    import flows._prefect_context as settings_reuse
    from flows.executor import local_cluster, task_runner

    os.environ["PREFECT_API_URL"] = server.api_url
    os.environ["PREFECT_API_SSL_CERT_FILE"] = cert_file  # inherited by the worker spawned below
    os.environ[settings_reuse.SWITCH] = "1" if reuse else "0"  # read by the worker when it imports flows.executor
    if reuse:
        settings_reuse.install()
    else:
        settings_reuse.uninstall()
    with (
        temporary_settings({PREFECT_API_URL: server.api_url, PREFECT_API_SSL_CERT_FILE: cert_file}),
        local_cluster(1) as address,
    ):
        noop_flow.with_options(task_runner=task_runner(1, address))(n=2)
        before, t = cpu_by_process(server_pid), time.perf_counter()
        noop_flow.with_options(task_runner=task_runner(1, address))(n=n)
        wall, after = time.perf_counter() - t, cpu_by_process(server_pid)
    return {k: (after[k] - before[k]) / n * 1000 for k in after}, wall


def idle_cluster(settings: dict[str, object], workers: int, seconds: float) -> tuple[float, list[float]]:
    """(this process, [each worker]) CPU as a share of one core, for an idle local cluster under ``settings``."""
    import dask
    from distributed import Client, LocalCluster

    with (
        dask.config.set(settings),
        LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        ) as cluster,
        Client(cluster, set_as_default=False) as client,
    ):
        pids = list(client.run(os.getpid).values())
        time.sleep(2)  # past the start-up
        me, procs = psutil.Process(), [psutil.Process(pid) for pid in pids]
        before = [sum(p.cpu_times()[:2]) for p in (me, *procs)]
        time.sleep(seconds)
        after = [sum(p.cpu_times()[:2]) for p in (me, *procs)]
    shares = [(a - b) / seconds for a, b in zip(after, before, strict=True)]
    return shares[0], shares[1:]


def idle_table(repeats: int, seconds: float, cluster_sizes: tuple[int, ...] = (1, 2)) -> None:
    import dask
    import distributed  # noqa: F401  (registers distributed's defaults in Dask's config, read next)

    from flows._env import DASK_SETTINGS

    defaults = {key: dask.config.get(key) for key in DASK_SETTINGS}  # before anything here changes them
    ways = {"Dask's defaults": defaults, "ours (DASK_SETTINGS)": DASK_SETTINGS}
    print(f"\nan idle local cluster, {seconds:.0f} s; CPU as % of a core, this process (scheduler, nannies) / workers:")
    for workers in cluster_sizes:
        seen: dict[str, list[str]] = {name: [] for name in ways}
        for _ in range(repeats):
            for name, settings in ways.items():
                mine, theirs = idle_cluster(settings, workers, seconds)
                seen[name].append(f"{mine:.1%} / " + ", ".join(f"{w:.1%}" for w in theirs))
        for name, cells in seen.items():
            print(f"  {workers} worker(s), {name}: " + "; ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--idle-seconds", type=float, default=20.0)
    ap.add_argument(
        "--small", action="store_true", help="6 tasks, 1 s idle on 1 worker, once each way (smoke run, not the figure)"
    )
    args = ap.parse_args()
    if args.small:
        args.tasks, args.repeats, args.idle_seconds = 6, 1, 1.0
    idle_table(args.repeats, args.idle_seconds, (1,) if args.small else (1, 2))

    import certifi
    from prefect.server.api.server import SubprocessASGIServer

    from flows._server import PLAIN_HTTP_CA

    bundle = os.environ.get("SSL_CERT_FILE") or certifi.where()
    one = str(PLAIN_HTTP_CA)
    ways = {
        "Prefect's default": (bundle, False),
        "one certificate": (one, False),
        "ours (one certificate, settings reused)": (one, True),
    }
    contexts = {"CA bundle": bundle, "one certificate": one}
    timed = ", ".join(f"{k} {ssl_context_ms(v):.2f}" for k, v in contexts.items())
    print(f"one API client's SSL context, CPU ms: {timed}")
    server = SubprocessASGIServer()
    server.start()
    server_pid = server.server_process.pid
    results: dict[str, list[tuple[dict[str, float], float]]] = {name: [] for name in ways}
    try:
        for _ in range(args.repeats):
            for name, (cert_file, reuse) in ways.items():
                results[name].append(one_way(server, server_pid, cert_file, reuse, args.tasks))
    finally:
        server.stop()

    print(f"{args.tasks} no-op tasks per flow, 1 worker; CPU ms per task (flow process / server / worker), wall s:")
    totals = {}
    for name, runs in results.items():
        cells = "; ".join(
            f"{r['flow process']:.0f} / {r['server']:.0f} / {r['worker']:.0f}, {w:.2f} s" for r, w in runs
        )
        totals[name] = [sum(r.values()) for r, _ in runs]
        print(f"  {name}: {cells}")
    default, one_certificate, ours = (min(v) for v in totals.values())
    print(
        f"all processes, best of {args.repeats}: default {default:.0f} ms, one certificate {one_certificate:.0f} ms, "
        f"ours {ours:.0f} ms per task ({default / ours:.2f}× less CPU than the default, "
        f"{one_certificate / ours:.2f}× less than one certificate alone)"
    )


if __name__ == "__main__":
    main()
