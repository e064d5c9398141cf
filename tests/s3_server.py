"""A real S3-compatible server on this machine for the tests: moto's server mode (moto[server],
pinned in requirements.txt), started as a subprocess on 127.0.0.1 on a free port, spoken to over
HTTP by pyarrow's own S3 client, exactly as a bucket elsewhere would be.

The tests reach it the way a user reaches a bucket: through the AWS variables (ENV below) that
pyarrow.fs.FileSystem.from_uri honours; nothing in the project is told it is a test server.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from typing import IO

import pyarrow.fs as pafs

from pipeline.io.store import StorePath

#: Seconds the server may take to listen (importing moto takes about 1 s here).
START_TIMEOUT_S = 60
STOP_TIMEOUT_S = 10


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class S3Server:
    """A running moto server: its endpoint and its process."""

    endpoint: str  # http://127.0.0.1:PORT
    process: subprocess.Popen
    log: IO[bytes]  # the server's output (a line a request), read when it fails

    @property
    def env(self) -> dict[str, str]:
        """The variables a user sets to reach an S3-compatible server (any keys: moto takes
        them all); no metadata-service lookups for credentials, one region."""
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_REGION": "us-east-1",
            "AWS_EC2_METADATA_DISABLED": "true",
        }

    def output(self) -> str:
        """The end of what the server printed."""
        self.log.seek(0)
        return self.log.read().decode(errors="replace")[-2000:]

    def create_bucket(self) -> str:
        """A new empty bucket of a name of its own; returns the name."""
        name = f"test-{uuid.uuid4().hex[:16]}"
        fs = pafs.S3FileSystem(
            endpoint_override=self.endpoint,
            access_key="testing",
            secret_key="testing",
            region="us-east-1",
            allow_bucket_creation=True,
        )
        fs.create_dir(name)
        return name


def start_s3_server() -> S3Server:
    """Start moto's server on a free port of 127.0.0.1 and wait until it listens."""
    port = free_port()
    # A file, not a pipe (a full pipe would stall the server); closed by stop_s3_server.
    log = tempfile.TemporaryFile()  # noqa: SIM115
    process = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: stopped without touching others
    )
    server = S3Server(f"http://127.0.0.1:{port}", process, log)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"moto server exited: {server.output()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return server
        except OSError:
            if time.monotonic() > deadline:
                stop_s3_server(server)
                raise RuntimeError(f"moto server did not listen on port {port}") from None
            time.sleep(0.05)


def stop_s3_server(server: S3Server) -> None:
    """Stop the server's process group (SIGTERM, then SIGKILL) and wait for it."""
    group = server.process.pid
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(group, sig)
        except ProcessLookupError:
            break
        try:
            server.process.wait(timeout=STOP_TIMEOUT_S)
            break
        except subprocess.TimeoutExpired:
            continue
    server.log.close()


def store_objects(prefix: StorePath) -> dict[str, bytes]:
    """Every object under a prefix, by its key relative to the prefix, with its bytes."""
    return {
        path.relative_to(prefix).as_posix(): path.read_bytes() for path in sorted(prefix.files())
    }
