"""A moto S3 server for tests (``tests.services.moto_server``) with the few helpers tests need."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import urllib.request
from collections.abc import Iterator
from pathlib import Path

# Distinctive values: tests search every stored object and every output for them.
TEST_KEY_ID = "AKIAPIV3ETLTESTKEY01"
TEST_SECRET = "piv3etl-test-secret-9d2f41c7"
_names = itertools.count()


class S3Server:
    def __init__(self, endpoint: str):
        import boto3

        self.endpoint = endpoint
        self.client = boto3.client(
            "s3",
            endpoint_url=endpoint,
            aws_access_key_id=TEST_KEY_ID,
            aws_secret_access_key=TEST_SECRET,
            region_name="us-east-1",
        )

    @property
    def env(self) -> dict[str, str]:
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": TEST_KEY_ID,
            "AWS_SECRET_ACCESS_KEY": TEST_SECRET,
            "AWS_REGION": "us-east-1",
        }

    def bucket(self, hint: str = "b") -> str:
        name = f"piv3etl-{hint}-{os.getpid()}-{next(_names)}".lower().replace("_", "-")[:63]
        self.client.create_bucket(Bucket=name)
        return name

    def upload(self, local: Path, bucket: str, prefix: str) -> str:
        """Upload a local tree; returns its s3:// URL."""
        for p in sorted(Path(local).rglob("*")):
            if p.is_file():
                self.client.upload_file(str(p), bucket, f"{prefix}/{p.relative_to(local).as_posix()}")
        return f"s3://{bucket}/{prefix}"

    def keys(self, bucket: str, prefix: str = "") -> dict[str, tuple[str, int]]:
        """key → (etag, size) of every object under ``prefix``."""
        out = {}
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
            for o in page.get("Contents", []):
                out[o["Key"]] = (o["ETag"], o["Size"])
        return out

    def objects(self, bucket: str) -> Iterator[tuple[str, bytes]]:
        for key in self.keys(bucket):
            yield key, self.client.get_object(Bucket=bucket, Key=key)["Body"].read()

    @contextlib.contextmanager
    def recording(self) -> Iterator[list[dict]]:
        """Record every request moto receives inside the block (the list fills when the block ends)."""
        requests: list[dict] = []
        api = f"{self.endpoint}/moto-api/recorder"
        urllib.request.urlopen(urllib.request.Request(f"{api}/reset-recording", method="POST"))
        urllib.request.urlopen(urllib.request.Request(f"{api}/start-recording", method="POST"))
        try:
            yield requests
        finally:
            urllib.request.urlopen(urllib.request.Request(f"{api}/stop-recording", method="POST"))
            data = urllib.request.urlopen(f"{api}/download-recording").read().decode()
            requests.extend(json.loads(line) for line in data.splitlines() if line.strip())
