"""Real `cmpc` processes for tests: router and traffic on loopback (each test with its own port and
namespace), and batches (studies, campaigns) stopped by a signal."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import time
import uuid
from pathlib import Path

from ground.launch import CMPC, Router
from ground.ports import free_tcp_port


def unique_ns() -> str:
    return f"test-{uuid.uuid4().hex[:10]}"


@contextlib.contextmanager
def process(*args: str, timeout_s: float = 5.0):
    proc = subprocess.Popen([*CMPC, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.stdout_text, proc.stderr_text = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.stdout_text, proc.stderr_text = proc.communicate()
            raise AssertionError(f"cmpc {args[0]} did not stop within {timeout_s} s of SIGTERM") from None


@contextlib.contextmanager
def router(*args: str):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with process(*Router(endpoint).argv(), *args) as proc:
        deadline = time.monotonic() + 15.0
        while True:  # wait until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError("cmpc router did not start")
            time.sleep(0.05)
        yield endpoint, proc


def wait_for(predicate, timeout_s: float, what: str, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def stop_batch_after(args: list[str], runs: Path, records: int, sig: int, timeout_s: float = 240.0):
    """Run ``cmpc *args`` (a study or a campaign), send ``sig`` once ``runs`` holds ``records``
    lines, and return (exit code, stderr)."""
    proc = subprocess.Popen([*CMPC, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if runs.exists() and len(runs.read_text().splitlines()) >= records:
                break
            time.sleep(0.05)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode, err


def run_watching_dashboard(args: list[str], http: int, looks: dict, timeout_s: float = 180.0):
    """Run ``cmpc *args`` (started with ``--monitor 127.0.0.1:<http>``) to its end while polling its
    dashboard's snapshot; return (exit code, stderr, the names of ``looks`` (name -> predicate of a
    snapshot) seen true at least once)."""
    import json
    import urllib.request

    proc = subprocess.Popen([*CMPC, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = set()
    try:
        deadline = time.monotonic() + timeout_s
        while proc.poll() is None and time.monotonic() < deadline and len(seen) < len(looks):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{http}/api/snapshot", timeout=2) as resp:
                    snap = json.loads(resp.read())
                seen |= {name for name, look in looks.items() if look(snap)}
            except OSError:
                pass
            time.sleep(0.2)
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err, seen
