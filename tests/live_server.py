"""The API app under a real uvicorn, in a thread of the test process, on a free loopback port:
the tests that need their own settings talk to it over real HTTP (`amr serve` in its own process
is test_api.py's `amr_serve`)."""

import socket
import subprocess
import threading
import time
from contextlib import contextmanager

import httpx
import uvicorn

from amr.api import ApiSettings, create_app


@contextmanager
def serving(settings: ApiSettings, **app_options):
    """Yields an httpx.Client on the running app; the model may still be loading (see wait_ready)."""
    app = create_app(settings, **app_options)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    uvicorn_server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    thread = threading.Thread(target=uvicorn_server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while not uvicorn_server.started:
            assert time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        with httpx.Client(base_url=url, timeout=60) as client:
            yield client
    finally:
        uvicorn_server.should_exit = True
        thread.join(timeout=30)
        sock.close()


def wait_ready(url: str, timeout_s: float = 60.0, process: subprocess.Popen | None = None) -> None:
    """Until `url`/v2/health/ready answers 200 (the model loads in the background); fails at once
    when the server's `process` has exited."""
    url = url.rstrip("/")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"the server exited with {process.returncode}")
        try:
            if httpx.get(f"{url}/v2/health/ready", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{url} not ready within {timeout_s} s")
