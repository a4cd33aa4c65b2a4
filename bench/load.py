"""Load on a live `amr serve`: N clients posting a real pair for T seconds.

    .venv/bin/python bench/load.py [--clients 8] [--seconds 40] [--url URL [--pid PID]]
        [--bundle models/indoor] [--pair examples/synth_room] [--concurrency 2] [--queue 8]
        [--ignore-retry-after] [--out load.json]

Without --url it starts `amr serve` itself on a free loopback port, with the server's default
admission (AMR_MAX_CONCURRENCY 2, AMR_MAX_QUEUE 8) unless told otherwise, and stops it after.
Each client posts the pair's source.npy and target.npy to /v1/register/files, one request at a
time, and on a 503 waits the Retry-After it was given (a well-behaved client) unless
--ignore-retry-after. Reports, as JSON: requests, 2xx/503/other 4xx/5xx/transport-error counts,
req/s of 2xx answers, p50/p99 latency of the 2xx answers, and the server's resident memory
(VmRSS, sampled every 0.5 s from /proc/PID/status; needs the pid: ours, or --pid) over time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from pathlib import Path

import httpx
from http_bench import free_port, rss_mib, start_server

REPO = Path(__file__).resolve().parents[1]
RSS_PERIOD_S = 0.5


def percentile(values: list[float], share: float) -> float | None:
    """The nearest-rank percentile of `values` (share in 0..1), None when empty."""
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(share * len(ordered)) - 1))]


def client_loop(url: str, files: dict, deadline: float, honour_retry_after: bool, record: list, lock) -> None:
    """Posts the pair until the deadline; appends (status or None, latency s) for each request."""
    with httpx.Client(base_url=url, timeout=300) as client:
        while time.monotonic() < deadline:
            started = time.monotonic()
            try:
                response = client.post("/v1/register/files", files=files)
                status, retry_after = response.status_code, response.headers.get("retry-after")
            except httpx.TransportError:
                status, retry_after = None, None
            with lock:
                record.append((status, time.monotonic() - started))
            if status == 503 and honour_retry_after and retry_after:
                time.sleep(min(float(retry_after), max(0.0, deadline - time.monotonic())))


def sample_rss(pid: int, stop: threading.Event, started: float, samples: list) -> None:
    """Appends (seconds since start, VmRSS MiB) every RSS_PERIOD_S until stopped."""
    while not stop.is_set():
        samples.append((round(time.monotonic() - started, 1), round(rss_mib(pid), 1)))
        stop.wait(RSS_PERIOD_S)


def run_load(url: str, pid: int | None, pair: Path, clients: int, seconds: float, honour_retry_after: bool) -> dict:
    files = {"source": ("source.npy", (pair / "source.npy").read_bytes()),
             "target": ("target.npy", (pair / "target.npy").read_bytes())}
    record: list[tuple[int | None, float]] = []
    rss: list[tuple[float, float]] = []
    lock, stop = threading.Lock(), threading.Event()
    started = time.monotonic()
    sampler = threading.Thread(target=sample_rss, args=(pid, stop, started, rss), daemon=True) if pid else None
    if sampler:
        sampler.start()
    deadline = started + seconds
    threads = [threading.Thread(target=client_loop, args=(url, files, deadline, honour_retry_after, record, lock))
               for _ in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    elapsed = time.monotonic() - started  # includes the requests in flight at the deadline
    stop.set()
    if sampler:
        sampler.join()
    ok = [latency for status, latency in record if status is not None and 200 <= status < 300]
    statuses = [status for status, _ in record]
    rss_values = [value for _, value in rss]
    return {
        "clients": clients, "seconds": round(elapsed, 1), "requests": len(record),
        "ok": len(ok), "status_503": statuses.count(503),
        "status_4xx_other": sum(1 for s in statuses if s is not None and 400 <= s < 500),
        "status_5xx_other": sum(1 for s in statuses if s is not None and s >= 500 and s != 503),
        "transport_errors": statuses.count(None),
        "ok_per_s": round(len(ok) / elapsed, 3),
        "p50_s": None if not ok else round(statistics.median(ok), 3),
        "p99_s": None if not ok else round(percentile(ok, 0.99), 3),
        "rss_mib": None if not rss_values else {
            "first": rss_values[0], "max": max(rss_values), "last": rss_values[-1],
            # "seconds: MiB" every 5 s, so the timeline stays readable
            "timeline": [f"{at:g}: {value:g}" for at, value in rss if at % 5 < RSS_PERIOD_S]},
        "honour_retry_after": honour_retry_after,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--url", help="a running server; default: start `amr serve` here")
    parser.add_argument("--pid", type=int, help="the server's pid, for its RSS (with --url)")
    parser.add_argument("--bundle", type=Path, default=REPO / "models" / "indoor")
    parser.add_argument("--pair", type=Path, default=REPO / "examples" / "synth_room",
                        help="a folder with source.npy and target.npy")
    parser.add_argument("--concurrency", type=int, default=2, help="AMR_MAX_CONCURRENCY of the server we start")
    parser.add_argument("--queue", type=int, default=8, help="AMR_MAX_QUEUE of the server we start")
    parser.add_argument("--ignore-retry-after", action="store_true", help="retry a 503 at once")
    parser.add_argument("--out", type=Path, help="also write the report here (JSON)")
    args = parser.parse_args()
    process = None
    url, pid = args.url, args.pid
    if url is None:
        port = free_port()
        process = start_server(args.bundle, port, args.concurrency, threads=1, queue=args.queue)
        url, pid = f"http://127.0.0.1:{port}", process.pid
    try:
        report = run_load(url.rstrip("/"), pid, args.pair, args.clients, args.seconds, not args.ignore_retry_after)
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=60)
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
