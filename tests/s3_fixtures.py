"""A real S3-API server for the tests: moto's ThreadedMotoServer on 127.0.0.1, a fresh bucket per test.

Our code is pointed at it only through the standard AWS environment variables (endpoint, keys,
region), exactly as a user would point it at a real store; every byte goes over HTTP.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass

import logging

import pytest

_buckets = itertools.count()


@dataclass
class S3Server:
    host: str
    port: int

    @property
    def endpoint(self) -> str:
        return f"http://{self.host}:{self.port}"

    def env(self) -> dict[str, str]:
        return {"AWS_ENDPOINT_URL": self.endpoint, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                "AWS_DEFAULT_REGION": "us-east-1"}

    def client(self):
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint, aws_access_key_id="testing", aws_secret_access_key="testing",
                            region_name="us-east-1")

    def keys(self, bucket: str, prefix: str = "") -> list[str]:
        pages = self.client().get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
        return sorted(obj["Key"] for page in pages for obj in page.get("Contents", []))


class RestartableServer:
    """moto's S3 app served on 127.0.0.1 by werkzeug in a thread; `stop` closes the socket (clients get
    "connection refused"), and `start` on the same port serves the same, in-process state again."""

    def __init__(self, port: int = 0) -> None:
        self.port = port
        self._httpd = None

    def start(self) -> S3Server:
        import threading

        from moto.moto_server.werkzeug_app import DomainDispatcherApplication, MotoRequestHandler, create_backend_app
        from werkzeug.serving import make_server

        logging.getLogger("werkzeug").setLevel(logging.ERROR)
        self._httpd = make_server("127.0.0.1", self.port, DomainDispatcherApplication(create_backend_app), threaded=True,
                                  request_handler=MotoRequestHandler)
        self.port = self._httpd.server_port
        threading.Thread(target=self._httpd.serve_forever, daemon=True).start()
        return S3Server("127.0.0.1", self.port)

    def stop(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None


@pytest.fixture(scope="session")
def s3_server():
    """One threaded moto server for the whole session (stopped afterwards)."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # not a line per request
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield S3Server(host, port)
    server.stop()


@pytest.fixture()
def s3_bucket(s3_server: S3Server, monkeypatch, tmp_path) -> str:
    """A fresh, empty bucket; the AWS variables point at the test server and the cache at a temp folder.

    Returns the ``s3://`` URI of the bucket.
    """
    for name, value in s3_server.env().items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    monkeypatch.setenv("G3DLF_DATA_CACHE", str(tmp_path / "g3dlf-cache"))
    bucket = f"test-{os.getpid()}-{next(_buckets)}"
    s3_server.client().create_bucket(Bucket=bucket)
    return f"s3://{bucket}"


def upload_tree(server: S3Server, folder, uri: str) -> str:
    """Copy a local folder to ``s3://bucket/prefix`` with boto3 (the test's own client, not our code); returns the URI."""
    from pathlib import Path

    bucket, _, prefix = uri.removeprefix("s3://").partition("/")
    client = server.client()
    root = Path(folder)
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        client.upload_file(str(path), bucket, f"{prefix}/{path.relative_to(root).as_posix()}".lstrip("/"))
    return uri


def object_bytes(server: S3Server, uri: str) -> bytes:
    bucket, _, key = uri.removeprefix("s3://").partition("/")
    return server.client().get_object(Bucket=bucket, Key=key)["Body"].read()
