"""S3 settings for a store or input URL: endpoint, region and credentials, resolved once, never shown.

Sources, highest first: ``--storage-option KEY=VALUE`` pairs, then the standard AWS chain as botocore reads it
(``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` / ``AWS_SESSION_TOKEN``, ``AWS_PROFILE`` and the shared
``credentials`` / ``config`` files, ``AWS_ENDPOINT_URL[_S3]``, ``AWS_REGION``). The resolved values are handed
explicitly to every client that talks to the bucket (obstore or s3fs for arrays, delta-rs for the tables, DuckDB's
``httpfs`` for ``sql``), so all of them see the same bucket with the same identity.

Secrets live in memory only: ``repr`` shows them as ``***``, and ``redact`` removes them from any text that is
printed, logged or stored (``runs.params`` holds URLs, never options).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from piv3etl.errors import ConfigError, StorageAccessError

# Accepted --storage-option keys, each with the AWS-style spelling users also know.
_ALIASES = {
    "endpoint_url": "endpoint_url",
    "endpoint": "endpoint_url",
    "aws_endpoint_url": "endpoint_url",
    "region": "region",
    "aws_region": "region",
    "region_name": "region",
    "access_key_id": "access_key_id",
    "key": "access_key_id",
    "aws_access_key_id": "access_key_id",
    "secret_access_key": "secret_access_key",
    "secret": "secret_access_key",
    "aws_secret_access_key": "secret_access_key",
    "session_token": "session_token",
    "token": "session_token",
    "aws_session_token": "session_token",
    "profile": "profile",
    "aws_profile": "profile",
    "allow_http": "allow_http",
    "aws_allow_http": "allow_http",
    # which client writes and reads the arrays: s3fs (default) or obstore — bench/object_store.py
    "array_client": "array_client",
}
SECRET_KEYS = frozenset({"secret_access_key", "session_token"})
ARRAY_CLIENTS = ("s3fs", "obstore")
# s3fs because it survives fork(): obstore hangs in a forked child, e.g. a torch DataLoader worker. On speed
# neither client is clearly ahead (bench/object_store.py, bench/README.md: their order changed between two
# repetitions of the same ingest). Store objects (leases, staged rows, conditional writes) go through obstore in
# the process that runs the job.
DEFAULT_ARRAY_CLIENT = "s3fs"


def parse_storage_options(pairs: list[str] | tuple[str, ...] | None) -> dict[str, str]:
    """``["endpoint_url=http://…", "region=eu-west-1"]`` → canonical keys. Unknown keys are refused (a typo
    would otherwise fall back silently to another endpoint or identity)."""
    out: dict[str, str] = {}
    for pair in pairs or ():
        name, sep, value = pair.partition("=")
        key = _ALIASES.get(name.strip().lower())
        if not sep or key is None:
            known = ", ".join(sorted(set(_ALIASES.values())))
            shown = name.strip() if sep else "(no KEY=VALUE)"
            raise ConfigError(f"--storage-option {shown}: expected KEY=VALUE with KEY one of {known}")
        out[key] = value.strip()
    if out.get("array_client", DEFAULT_ARRAY_CLIENT) not in ARRAY_CLIENTS:
        raise ConfigError(f"--storage-option array_client={out['array_client']}: choose {' or '.join(ARRAY_CLIENTS)}")
    return out


@dataclass(frozen=True)
class S3Settings:
    """Everything a client needs to reach one bucket. ``repr`` hides the secrets."""

    region: str
    endpoint_url: str | None = None
    access_key_id: str | None = field(default=None, repr=False)
    secret_access_key: str | None = field(default=None, repr=False)
    session_token: str | None = field(default=None, repr=False)
    allow_http: bool = False
    array_client: str = DEFAULT_ARRAY_CLIENT

    def __repr__(self) -> str:
        key = "***" if self.access_key_id else None
        return (
            f"S3Settings(region={self.region!r}, endpoint_url={self.endpoint_url!r}, access_key_id={key!r}, "
            f"allow_http={self.allow_http}, array_client={self.array_client!r})"
        )

    def secrets(self) -> list[str]:
        return [s for s in (self.access_key_id, self.secret_access_key, self.session_token) if s]

    # -- the same settings in each client's vocabulary ------------------------------------------------------------

    def obstore_kwargs(self) -> dict[str, Any]:
        from datetime import timedelta

        kwargs: dict[str, Any] = {
            "region": self.region,
            # Fail in seconds, not after object_store's default 3 minutes of retries, when the endpoint
            # is down; transient errors are still retried with backoff.
            "retry_config": {
                "max_retries": 4,
                "retry_timeout": timedelta(seconds=20),
                "backoff": {
                    "init_backoff": timedelta(milliseconds=100),
                    "max_backoff": timedelta(seconds=5),
                    "base": 2,
                },
            },
            "client_options": {"allow_http": self.allow_http, "connect_timeout": "5s", "timeout": "120s"},
        }
        if self.endpoint_url:
            kwargs["endpoint"] = self.endpoint_url
            kwargs["virtual_hosted_style_request"] = False
        if self.access_key_id:
            kwargs.update(access_key_id=self.access_key_id, secret_access_key=self.secret_access_key)
            if self.session_token:
                kwargs["session_token"] = self.session_token
        else:
            kwargs["skip_signature"] = True
        return kwargs

    def s3fs_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {
            "client_kwargs": {"region_name": self.region},
            "config_kwargs": {"connect_timeout": 5, "retries": {"max_attempts": 4, "mode": "standard"}},
        }
        if self.endpoint_url:
            kwargs["endpoint_url"] = self.endpoint_url
        if self.access_key_id:
            kwargs.update(key=self.access_key_id, secret=self.secret_access_key, token=self.session_token)
        else:
            kwargs["anon"] = True
        return kwargs

    def delta_options(self) -> dict[str, str]:
        opts = {
            "AWS_REGION": self.region,
            # S3 conditional writes (If-None-Match) make concurrent Delta commits safe without a lock table.
            "conditional_put": "etag",
            "AWS_ALLOW_HTTP": "true" if self.allow_http else "false",
            "connect_timeout": "5s",
            "timeout": "120s",
            "max_retries": "4",
            "retry_timeout": "20s",
        }
        if self.endpoint_url:
            opts["AWS_ENDPOINT_URL"] = self.endpoint_url
            opts["AWS_VIRTUAL_HOSTED_STYLE_REQUEST"] = "false"
        if self.access_key_id:
            opts.update(AWS_ACCESS_KEY_ID=self.access_key_id, AWS_SECRET_ACCESS_KEY=self.secret_access_key or "")
            if self.session_token:
                opts["AWS_SESSION_TOKEN"] = self.session_token
        else:
            opts["AWS_SKIP_SIGNATURE"] = "true"
        return opts

    def duckdb_secret(self, name: str = "piv3etl_s3") -> str:
        """``CREATE SECRET`` for DuckDB's httpfs (DDL takes no parameters: values are quoted here)."""
        parts = ["TYPE s3", f"REGION {_sql(self.region)}"]
        if self.access_key_id:
            parts += [f"KEY_ID {_sql(self.access_key_id)}", f"SECRET {_sql(self.secret_access_key or '')}"]
            if self.session_token:
                parts.append(f"SESSION_TOKEN {_sql(self.session_token)}")
        if self.endpoint_url:
            split = urlsplit(self.endpoint_url)
            parts += [
                f"ENDPOINT {_sql(split.netloc)}",
                "URL_STYLE 'path'",
                f"USE_SSL {'true' if split.scheme == 'https' else 'false'}",
            ]
        return f"CREATE OR REPLACE SECRET {name} ({', '.join(parts)})"


def _sql(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def resolve_s3(options: dict[str, str], url: str) -> S3Settings:
    """Resolve the settings for ``url`` (see module doc). Raises ``StorageAccessError`` when a named profile
    does not exist; no credentials at all means unsigned (public-bucket) requests."""
    import botocore.exceptions
    import botocore.session

    profile = options.get("profile") or os.environ.get("AWS_PROFILE") or None
    try:
        session = botocore.session.Session(profile=profile)
        scoped = session.get_scoped_config()
        creds = session.get_credentials()
    except botocore.exceptions.ProfileNotFound as exc:
        raise StorageAccessError(
            f"{url}: AWS profile {profile!r} not found ({exc}); check AWS_PROFILE or ~/.aws/config"
        ) from exc
    frozen = creds.get_frozen_credentials() if creds is not None else None
    endpoint = (
        options.get("endpoint_url")
        or os.environ.get("AWS_ENDPOINT_URL_S3")
        or os.environ.get("AWS_ENDPOINT_URL")
        or scoped.get("endpoint_url")
        or None
    )
    region = (
        options.get("region")
        or os.environ.get("AWS_REGION")
        or os.environ.get("AWS_DEFAULT_REGION")
        or scoped.get("region")
        or "us-east-1"
    )
    allow_http = options.get("allow_http", "").lower() in ("1", "true", "yes") or bool(
        endpoint and endpoint.startswith("http://")
    )
    key = options.get("access_key_id") or (frozen.access_key if frozen else None)
    secret = options.get("secret_access_key") or (frozen.secret_key if frozen else None)
    if key and not secret:
        raise StorageAccessError(f"{url}: an access key id without a secret access key; set both")
    token = options.get("session_token") or (frozen.token if frozen and not options.get("access_key_id") else None)
    return S3Settings(
        region=region,
        endpoint_url=endpoint,
        access_key_id=key,
        secret_access_key=secret,
        session_token=token,
        allow_http=allow_http,
        array_client=options.get("array_client", DEFAULT_ARRAY_CLIENT),
    )


_KEY_VALUE_SECRET = re.compile(r"(?i)((?:secret|token|password|signature|credential)[\w-]*\s*[=:]\s*)([^\s,&'\"]+)")


def redact(text: str, secrets: list[str] | tuple[str, ...] = ()) -> str:
    """``text`` without the given secret values, and without anything that looks like ``secret=…`` (signed URLs,
    option dumps): for messages, logs and stored parameters."""
    for s in sorted((s for s in secrets if s and len(s) >= 4), key=len, reverse=True):
        text = text.replace(s, "***")
    return _KEY_VALUE_SECRET.sub(r"\1***", text)
