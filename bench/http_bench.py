"""What the HTTP service costs over the in-process runtime, for one pair, in one run.

    .venv/bin/python bench/http_bench.py [--bundle models/indoor] [--source S --target T]
        [--voxel-size 0.002] [--repeats 10] [--clients 4] [--requests-per-client 8]

Starts `amr serve` on a free loopback port and prints, side by side:
- latency of the same registration in process and over HTTP (JSON rows, JSON base64 float32,
  multipart NPY), the overhead in ms and as a ratio, and the payload sizes;
- throughput with 1 and with N concurrent clients, against the runtime called from 1 and from N
  threads in process;
- the server's resident memory: idle once loaded, peak under load, idle after.

Ratios, not absolute figures, are what carries over between machines. Defaults: the bunny of
examples/ at a 2 mm voxel.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from amr.io import read_point_cloud
from amr.runtime.runtime import RegistrationOptions, Runtime

REPO = Path(__file__).resolve().parents[1]


def rss_mib(pid: int) -> float:
    """Resident set size of a process, MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def median_ms(run, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_server(bundle: Path, port: int, concurrency: int, threads: int, queue: int = 64) -> subprocess.Popen:
    """`amr serve` on the loopback port, returned once ready; queue: AMR_MAX_QUEUE."""
    env = {**os.environ, "AMR_MAX_CONCURRENCY": str(concurrency), "AMR_THREADS": str(threads),
           "AMR_MAX_QUEUE": str(queue), "AMR_MAX_BODY_BYTES": str(256 << 20), "OMP_NUM_THREADS": "1"}
    env.pop("AMR_API_KEY", None)
    process = subprocess.Popen([sys.executable, "-m", "amr.cli", "serve", "--port", str(port), "--bundle",
                                str(bundle), "--log-level", "warning"], cwd=REPO, env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"the server exited with {process.returncode}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=2).status_code == 200:
                return process
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    process.terminate()
    raise SystemExit("the server did not become ready within 120 s")


class PeakRss:
    """Samples a process's RSS every 20 ms on a thread while in use."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak, self._stop = pid, 0.0, threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_mib(self.pid))
            time.sleep(0.02)

    def __enter__(self) -> PeakRss:
        self._thread.start()
        return self

    def __exit__(self, *_) -> None:
        self._stop.set()
        self._thread.join()


def throughput(call, clients: int, per_client: int) -> float:
    """Registrations per second with `clients` threads each making `per_client` calls."""
    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        list(pool.map(lambda _: [call() for _ in range(per_client)], range(clients)))
    return clients * per_client / (time.perf_counter() - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", type=Path, default=REPO / "models" / "indoor")
    parser.add_argument("--source", type=Path, default=REPO / "examples" / "bunny" / "source.npy")
    parser.add_argument("--target", type=Path, default=REPO / "examples" / "bunny" / "target.npy")
    parser.add_argument("--voxel-size", type=float, default=0.002, help="the data's 2.5 cm equivalent")
    parser.add_argument("--repeats", type=int, default=10, help="timed requests per encoding")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--requests-per-client", type=int, default=8)
    parser.add_argument("--server-concurrency", type=int, default=2, help="AMR_MAX_CONCURRENCY of the server")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime threads per session")
    args = parser.parse_args()

    src, tgt = read_point_cloud(args.source), read_point_cloud(args.target)
    # float32 on the wire in every encoding, so every path registers the very same numbers.
    src, tgt = src.astype(np.float32).astype(np.float64), tgt.astype(np.float32).astype(np.float64)
    options = RegistrationOptions(voxel_size=args.voxel_size)
    runtime = Runtime.load(args.bundle, threads=args.threads)
    expected = runtime.register(src, tgt, options).transform  # also warms the sessions
    in_process_ms = median_ms(lambda: runtime.register(src, tgt, options), args.repeats)

    def encode_rows() -> bytes:
        return json.dumps({"source": src.tolist(), "target": tgt.tolist(),
                           "options": {"voxel_size": args.voxel_size}}).encode()

    def b64(points: np.ndarray) -> dict:
        return {"data": base64.b64encode(points.astype("<f4").tobytes()).decode(), "shape": list(points.shape)}

    def encode_base64() -> bytes:
        return json.dumps({"source": b64(src), "target": b64(tgt), "options": {"voxel_size": args.voxel_size}}).encode()

    def npy(points: np.ndarray) -> bytes:
        buffer = io.BytesIO()
        np.save(buffer, points.astype("<f4"))
        return buffer.getvalue()

    def encode_npy() -> tuple[bytes, bytes]:
        return npy(src), npy(tgt)

    port = free_port()
    server = start_server(args.bundle, port, args.server_concurrency, args.threads)
    url = f"http://127.0.0.1:{port}"
    rows = []
    try:
        time.sleep(1.0)  # let the warm-up's garbage settle before measuring idle memory
        idle_loaded = rss_mib(server.pid)
        client = httpx.Client(base_url=url, timeout=300)
        encodings = {
            "JSON rows": (encode_rows, lambda body: client.post("/v1/register", content=body,
                                                                 headers={"content-type": "application/json"})),
            "JSON base64 f32": (encode_base64, lambda body: client.post(
                "/v1/register", content=body, headers={"content-type": "application/json"})),
            "multipart NPY f32": (encode_npy, lambda files: client.post(
                "/v1/register/files", data={"voxel_size": str(args.voxel_size)},
                files={"source": ("s.npy", files[0]), "target": ("t.npy", files[1])})),
        }
        for name, (encode, send) in encodings.items():
            encode_ms = median_ms(encode, 3)
            body = encode()
            size = len(body) if isinstance(body, bytes) else sum(map(len, body))
            response = send(body)
            response.raise_for_status()
            if not np.allclose(response.json()["transform"], expected, atol=1e-9):
                raise SystemExit(f"{name}: the server's transform differs from the in-process one")
            latencies, server_side, compute = [], [], []
            for _ in range(args.repeats):
                start = time.perf_counter()
                response = send(body)
                latencies.append(time.perf_counter() - start)
                timings = response.json()["timings"]
                server_side.append(timings["server_s"])
                compute.append(timings["total_s"])
            # Per request, latency minus the server's compute: immune to the compute's own jitter.
            outside_compute = [latency - work for latency, work in zip(latencies, compute, strict=True)]
            rows.append((name, size, encode_ms, 1000 * statistics.median(latencies),
                         1000 * statistics.median(server_side), 1000 * statistics.median(compute),
                         1000 * statistics.median(outside_compute)))

        base64_body = encode_base64()

        def http_call() -> None:
            local = getattr(http_clients, "client", None)
            if local is None:
                local = http_clients.client = httpx.Client(base_url=url, timeout=300)
            local.post("/v1/register", content=base64_body, headers={"content-type": "application/json"}
                       ).raise_for_status()

        http_clients = threading.local()
        http_one = throughput(http_call, 1, args.requests_per_client)
        with PeakRss(server.pid) as peak:
            http_many = throughput(http_call, args.clients, args.requests_per_client)
        time.sleep(1.0)
        idle_after = rss_mib(server.pid)
    finally:
        server.terminate()
        server.wait(timeout=60)

    def in_process_call() -> None:
        runtime.register(src, tgt, options)

    local_one = throughput(in_process_call, 1, args.requests_per_client)
    local_many = throughput(in_process_call, args.clients, args.requests_per_client)

    manifest = runtime.manifest
    print(f"bundle {manifest.name} {manifest.version} (K={manifest.default_steps}) | pair {args.source.name} "
          f"{len(src)} pts + {args.target.name} {len(tgt)} pts, voxel {args.voxel_size:g} | "
          f"{os.cpu_count()} CPUs, server AMR_MAX_CONCURRENCY={args.server_concurrency}, "
          f"AMR_THREADS={args.threads} | median of {args.repeats}")
    print()
    print(f"{'path':<20} {'payload':>10} {'encode':>9} {'latency':>10} {'in server':>10} {'compute':>10} "
          f"{'HTTP part':>10} {'share':>7} {'vs in-proc':>10} {'ratio':>7}")
    print(f"{'in process':<20} {'-':>10} {'-':>9} {in_process_ms:>8.1f}ms {'-':>10} {in_process_ms:>8.1f}ms "
          f"{'-':>10} {'-':>7} {'-':>10} {1.0:>7.2f}")
    for name, size, encode_ms, latency_ms, in_server_ms, compute_ms, outside_ms in rows:
        print(f"{name:<20} {size / 1e6:>8.2f}MB {encode_ms:>7.1f}ms {latency_ms:>8.1f}ms {in_server_ms:>8.1f}ms "
              f"{compute_ms:>8.1f}ms {outside_ms:>8.1f}ms {outside_ms / latency_ms:>7.1%} "
              f"{latency_ms - in_process_ms:>+8.1f}ms {latency_ms / in_process_ms:>7.2f}")
    print("latency: the client's round trip, body encoded beforehand | in server: server_s, from the request's "
          "arrival | compute: the runtime's total_s | HTTP part: latency - compute per request (transfer, "
          "parsing, decoding, validation, response), and its share of the latency | vs in-proc, ratio: latency "
          "against the in-process median (includes the compute's jitter)")
    print()
    print(f"{'throughput (req/s)':<20} {'1 client':>10} {f'{args.clients} clients':>10} {'scaling':>8}")
    print(f"{'in process':<20} {local_one:>10.2f} {local_many:>10.2f} {local_many / local_one:>8.2f}")
    print(f"{'HTTP base64':<20} {http_one:>10.2f} {http_many:>10.2f} {http_many / http_one:>8.2f}")
    print(f"{'HTTP / in process':<20} {http_one / local_one:>10.2f} {http_many / local_many:>10.2f}")
    print()
    print(f"server RSS: idle loaded {idle_loaded:.0f} MiB | peak under {args.clients} clients {peak.peak:.0f} MiB | "
          f"idle after {idle_after:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
